//! The harness for tests across hosts (tests/common/netns.rs) and the `delay_proxy`
//! example it uses for added latency. The proxy tests run on loopback anywhere; the
//! namespace tests need root and `ip netns` and print `skipped: …` without them. Servers
//! inside namespaces are processes (a `python3 -c` echo, the proxy) started with
//! `ip netns exec`; clients are threads of the test switched into a namespace
//! ([`Net::run_in`]).

mod common;

use common::netns::{delay_proxy_bin, list_namespaces, skip_reason, Net, PREFIX};
use common::Proc;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream, UdpSocket};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

/// Skips the test (prints why and returns) when namespaces cannot be made here.
macro_rules! need_netns {
    () => {
        if let Some(why) = skip_reason() {
            eprintln!("skipped: {why}");
            return;
        }
    };
}

// ---------------------------------------------------------------------------------------
// The proxy on loopback

/// An echo server on 127.0.0.1 (a thread per connection, echoing until EOF, then closing);
/// its port.
fn echo_server() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    thread::spawn(move || {
        for conn in listener.incoming().flatten() {
            thread::spawn(move || {
                let mut back = conn.try_clone().unwrap();
                let _ = std::io::copy(&mut &conn, &mut back);
                let _ = back.shutdown(Shutdown::Write);
            });
        }
    });
    port
}

/// `delay_proxy ARGS…` (with `--max-seconds 120`, so it cannot outlive a stuck test by
/// long) started as `command`; waits for its `listening on ADDR` line and returns the
/// guard and ADDR.
fn start_proxy(mut command: Command, label: &str, args: &[&str]) -> (Proc, String) {
    let log = std::env::temp_dir().join(format!("strata-netns-{}-{label}.log", std::process::id()));
    let err = std::fs::File::create(&log).unwrap();
    let mut child = command
        .args(args)
        .args(["--max-seconds", "120"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(err)
        .spawn()
        .expect("delay_proxy starts");
    let stdout = child.stdout.take().unwrap();
    let proc = Proc { child, name: label.to_owned(), log };
    let (tx, rx) = mpsc::channel();
    thread::spawn(move || {
        let mut line = String::new();
        let _ = BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let line = rx
        .recv_timeout(Duration::from_secs(10))
        .unwrap_or_else(|_| panic!("{label}: no `listening on` line within 10 s"));
    let addr = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("{label} printed {line:?}"))
        .to_owned();
    (proc, addr)
}

/// The proxy on 127.0.0.1 in front of `to` with `delay_ms`.
fn loopback_proxy(to: u16, delay_ms: &str) -> (Proc, String) {
    let to = format!("127.0.0.1:{to}");
    start_proxy(Command::new(delay_proxy_bin()), &format!("proxy-{delay_ms}ms"), &["--listen", "127.0.0.1:0", "--to", &to, "--delay-ms", delay_ms])
}

/// A deterministic pattern that is not periodic at any chunk size a socket would use.
fn pattern(len: usize) -> Vec<u8> {
    let mut x: u32 = 0x9e37_79b9;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x as u8
        })
        .collect()
}

/// Sends `data` through `addr` and reads back what the echo returns until EOF.
fn echo_through(addr: &str, data: &[u8]) -> Vec<u8> {
    let conn = TcpStream::connect(addr).unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut reader = conn.try_clone().unwrap();
    let back = thread::spawn(move || {
        let mut got = Vec::new();
        reader.read_to_end(&mut got).expect("read the echo");
        got
    });
    (&conn).write_all(data).unwrap();
    conn.shutdown(Shutdown::Write).unwrap();
    back.join().unwrap()
}

/// The shortest of `n` round trips of a 4-byte message through `addr`.
fn min_round_trip(addr: &str, n: usize) -> Duration {
    let mut conn = TcpStream::connect(addr).unwrap();
    conn.set_nodelay(true).unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut best = Duration::MAX;
    for i in 0..n as u32 {
        let msg = i.to_le_bytes();
        let t = Instant::now();
        conn.write_all(&msg).unwrap();
        let mut got = [0u8; 4];
        conn.read_exact(&mut got).unwrap();
        best = best.min(t.elapsed());
        assert_eq!(got, msg);
    }
    best
}

/// 1 MiB of a pattern through the proxy (20 ms) to an echo server and back arrives intact
/// and in order, and the proxy passes the sender's close on (the echo's EOF ends the read).
#[test]
fn a_megabyte_crosses_the_delay_proxy_both_ways_intact_and_in_order() {
    let (_proxy, addr) = loopback_proxy(echo_server(), "20");
    let data = pattern(1 << 20);
    let got = echo_through(&addr, &data);
    assert_eq!(got.len(), data.len(), "bytes lost or added");
    let first_diff = got.iter().zip(&data).position(|(a, b)| a != b);
    assert_eq!(first_diff, None, "the echo differs from what was sent");
}

/// A round trip of a small message through the proxy takes at least twice its delay
/// (20 ms each way), on every one of 10 trips. Only the lower bound is asserted.
#[test]
fn a_round_trip_through_the_delay_proxy_takes_at_least_twice_its_delay() {
    let (_proxy, addr) = loopback_proxy(echo_server(), "20");
    let best = min_round_trip(&addr, 10);
    eprintln!("shortest of 10 round trips with 20 ms each way: {best:?}");
    assert!(best >= Duration::from_millis(40), "round trip {best:?} < 2 × 20 ms");
}

/// With `--delay-ms 0` the proxy still forwards: a round trip and 1 MiB intact.
#[test]
fn the_delay_proxy_with_no_delay_still_forwards() {
    let (_proxy, addr) = loopback_proxy(echo_server(), "0");
    let best = min_round_trip(&addr, 3);
    eprintln!("shortest of 3 round trips with no delay: {best:?}");
    let data = pattern(1 << 20);
    assert!(echo_through(&addr, &data) == data, "the echo differs from what was sent");
}

/// A UDP echo server on 127.0.0.1:`port` (0: any free port); its port.
fn udp_echo_server(port: u16) -> u16 {
    let socket = UdpSocket::bind(("127.0.0.1", port)).unwrap();
    let port = socket.local_addr().unwrap().port();
    thread::spawn(move || {
        let mut buf = [0u8; 65536];
        while let Ok((n, from)) = socket.recv_from(&mut buf) {
            let _ = socket.send_to(&buf[..n], from);
        }
    });
    port
}

/// `delay_proxy --udp` on 127.0.0.1 in front of UDP port `to`.
fn udp_loopback_proxy(to: u16, delay_ms: &str) -> (Proc, String) {
    let to = format!("127.0.0.1:{to}");
    start_proxy(Command::new(delay_proxy_bin()), &format!("udp-proxy-{delay_ms}ms"), &["--udp", "--listen", "127.0.0.1:0", "--to", &to, "--delay-ms", delay_ms])
}

/// A client socket on loopback sending to the proxy at `addr`, reading with `timeout`.
fn udp_client(addr: &str, timeout: Duration) -> UdpSocket {
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client.connect(addr).unwrap();
    client.set_read_timeout(Some(timeout)).unwrap();
    client
}

/// With `--udp` (the secure profile's QUIC): 200 datagrams of different sizes, one every
/// 0.5 ms (paced, as QUIC paces: a burst may overflow a socket buffer), all come back through the proxy (20 ms each way) intact and in order, none
/// sooner than twice the delay after it was sent.
#[test]
fn datagrams_cross_the_udp_delay_proxy_both_ways_intact_in_order_and_delayed() {
    let (_proxy, addr) = udp_loopback_proxy(udp_echo_server(0), "20");
    let client = udp_client(&addr, Duration::from_secs(5));
    let reader = client.try_clone().unwrap();
    // Read as they come (a socket buffer holds only so many), timestamped.
    let back = thread::spawn(move || {
        let mut buf = [0u8; 2048];
        (0..200)
            .map_while(|_| reader.recv(&mut buf).ok().map(|n| (Instant::now(), buf[..n].to_vec())))
            .collect::<Vec<_>>()
    });
    let data = pattern(200 * 1200);
    let mut sent = Vec::new();
    for i in 0..200 {
        let d = &data[i * 1200..i * 1200 + 1 + (i * 37) % 1200];
        sent.push((Instant::now(), d));
        client.send(d).unwrap();
        thread::sleep(Duration::from_micros(500));
    }
    let got = back.join().unwrap();
    assert_eq!(got.len(), sent.len(), "datagrams lost");
    for (i, ((t_sent, d), (t_back, echo))) in sent.iter().zip(&got).enumerate() {
        assert_eq!(echo.as_slice(), *d, "datagram {i} came back changed or out of order");
        let rtt = t_back.duration_since(*t_sent);
        assert!(rtt >= Duration::from_millis(40), "datagram {i} came back after {rtt:?} < 2 × 20 ms");
    }
}

/// A QUIC client that starts before its server: its first datagrams meet a closed port
/// (the proxy's upstream socket gets "connection refused"), and once the server is up the
/// same client, retrying, is answered: the way back stays open.
#[test]
fn a_udp_client_is_answered_once_a_late_server_comes_up() {
    let port = UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port(); // free, for now
    let (_proxy, addr) = udp_loopback_proxy(port, "1");
    let client = udp_client(&addr, Duration::from_millis(200));
    let mut buf = [0u8; 64];
    for _ in 0..3 {
        client.send(b"anyone?").unwrap();
        assert!(client.recv(&mut buf).is_err(), "an answer with no server");
    }
    udp_echo_server(port);
    let answered = (0..25).any(|_| {
        client.send(b"hello").unwrap();
        matches!(client.recv(&mut buf), Ok(5) if &buf[..5] == b"hello")
    });
    assert!(answered, "no answer within 5 s of the server coming up");
}

/// The proxy exits 0 on SIGTERM and on SIGINT, by itself after `--max-seconds`, answers
/// `--help` with its usage and refuses a missing `--to` with exit 2.
#[test]
fn the_delay_proxy_exits_0_on_sigterm_sigint_and_after_max_seconds() {
    let port = echo_server();
    for sig in ["TERM", "INT"] {
        let (mut proxy, _) = loopback_proxy(port, "5");
        proxy.signal(sig);
        assert_eq!(proxy.wait_exit(Duration::from_secs(5)), Some(0), "exit code after SIG{sig}");
    }
    let to = format!("127.0.0.1:{port}");
    let t = Instant::now();
    let status = Command::new(delay_proxy_bin())
        .args(["--listen", "127.0.0.1:0", "--to", &to, "--delay-ms", "1", "--max-seconds", "0.3"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(0), "exit code after --max-seconds 0.3");
    assert!(t.elapsed() >= Duration::from_millis(300), "exited after {:?}, before --max-seconds", t.elapsed());
    let help = Command::new(delay_proxy_bin()).arg("--help").output().unwrap();
    assert!(help.status.success() && String::from_utf8_lossy(&help.stdout).starts_with("usage: delay_proxy [--udp] --listen"));
    let bad = Command::new(delay_proxy_bin())
        .args(["--listen", "127.0.0.1:0", "--delay-ms", "1"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--to is required"), "{}", String::from_utf8_lossy(&bad.stderr));
}

// ---------------------------------------------------------------------------------------
// Namespaces

/// An echo server on ADDR PORT (argv 1, 2), a thread per connection.
const ECHO_PY: &str = "import socket, sys, threading
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((sys.argv[1], int(sys.argv[2]))); s.listen()
def echo(c):
    with c:
        while d := c.recv(65536): c.sendall(d)
while True:
    c, _ = s.accept(); threading.Thread(target=echo, args=(c,), daemon=True).start()
";

/// One connection from a thread inside namespace `from` to `addr:port`, with `timeout` for
/// the connect and for the reply: sends `ping`, expects it back; `Ok(round trip)` or
/// `Err(what failed, after how long)`.
fn ping(net: &Net, from: &str, addr: &str, port: u16, timeout: Duration) -> Result<Duration, String> {
    let to: std::net::SocketAddr = format!("{addr}:{port}").parse().unwrap();
    net.run_in(from, move || {
        let t0 = Instant::now();
        let fail = |what: &str, e: std::io::Error| format!("{what} {to}: {e} after {:?}", t0.elapsed());
        let mut c = TcpStream::connect_timeout(&to, timeout).map_err(|e| fail("connect", e))?;
        c.set_nodelay(true).unwrap();
        c.set_read_timeout(Some(timeout)).unwrap();
        let t1 = Instant::now();
        c.write_all(b"ping").map_err(|e| fail("send to", e))?;
        let mut got = [0u8; 4];
        c.read_exact(&mut got).map_err(|e| fail("reply from", e))?;
        assert_eq!(&got, b"ping");
        Ok(t1.elapsed())
    })
}

/// Pings until it works (the server takes a moment to start), or panics after 10 s.
fn ping_until_up(net: &Net, from: &str, addr: &str, port: u16) -> Duration {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match ping(net, from, addr, port, Duration::from_secs(1)) {
            Ok(rtt) => return rtt,
            Err(e) => assert!(Instant::now() < deadline, "{from} → {addr}:{port} not up within 10 s: {e}"),
        }
        thread::sleep(Duration::from_millis(50));
    }
}

/// A star hub/arm/ops/intruder: every namespace has its address and a working `lo`; a TCP
/// connection from ops reaches an echo server in arm across the bridge; after
/// `set_link("ops", false)` a connect from ops does not succeed within 1 s while intruder
/// still reaches arm (the cut is of ops's link only); after `set_link("ops", true)` ops
/// reaches arm again.
#[test]
fn ops_reaches_arm_across_the_bridge_until_its_link_is_cut_and_again_once_restored() {
    need_netns!();
    let net = Net::star(&["hub", "arm", "ops", "intruder"]).unwrap();
    for (name, addr) in [("hub", "10.77.0.1"), ("arm", "10.77.0.2"), ("ops", "10.77.0.3"), ("intruder", "10.77.0.4")] {
        assert_eq!(net.address(name), addr);
        let ip = net.command(name, "ip").args(["-o", "addr", "show"]).output().unwrap();
        let text = String::from_utf8_lossy(&ip.stdout);
        assert!(text.contains(&format!("inet {addr}/24")), "{name}: {text}");
        let lo = net.run_in(name, || {
            let l = TcpListener::bind("127.0.0.1:0")?;
            TcpStream::connect(l.local_addr()?).map(|_| ())
        });
        assert!(lo.is_ok(), "no loopback connection in {name}: {lo:?}");
    }
    let arm = net.address("arm").to_owned();
    let _echo = net.spawn("arm", "echo", "python3", &["-c", ECHO_PY, &arm, "7000"]);
    let rtt = ping_until_up(&net, "ops", &arm, 7000);
    eprintln!("ops → arm round trip {rtt:?}");

    net.set_link("ops", false);
    let t = Instant::now();
    let cut = ping(&net, "ops", &arm, 7000, Duration::from_secs(1));
    eprintln!("ops → arm with the link cut: {cut:?} after {:?}", t.elapsed());
    assert!(cut.is_err(), "ops reached arm through a cut link: {cut:?}");
    ping(&net, "intruder", &arm, 7000, Duration::from_secs(5)).expect("intruder reaches arm while ops is cut");

    let t = Instant::now();
    net.set_link("ops", true);
    let back = ping_until_up(&net, "ops", &arm, 7000);
    eprintln!("ops → arm again {:?} after restoring the link (round trip {back:?})", t.elapsed());
}

/// A TCP connection made from inside ops (a thread in its namespace) to arm's echo
/// survives a 1.5 s cut like one over a pulled cable: while cut, a message gets no
/// answer (nor an error); once restored, TCP's retransmission delivers it and the echo
/// comes back on the same connection.
#[test]
fn an_established_connection_stalls_while_the_link_is_cut_and_resumes_after() {
    need_netns!();
    let net = Net::star(&["hub", "arm", "ops"]).unwrap();
    let arm = net.address("arm").to_owned();
    let _echo = net.spawn("arm", "echo", "python3", &["-c", ECHO_PY, &arm, "7000"]);
    ping_until_up(&net, "ops", &arm, 7000);
    let to = format!("{arm}:7000");
    let mut conn = net.run_in("ops", move || TcpStream::connect(to)).expect("connect from ops");
    conn.set_nodelay(true).unwrap();
    let mut got = [0u8; 5];
    conn.write_all(b"first").unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    conn.read_exact(&mut got).unwrap();
    assert_eq!(&got, b"first");

    net.set_link("ops", false);
    conn.write_all(b"cut!!").unwrap();
    conn.set_read_timeout(Some(Duration::from_millis(1500))).unwrap();
    let during = conn.read(&mut got);
    assert!(
        matches!(&during, Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut)),
        "a read across the cut link should time out, got {during:?}"
    );
    let t = Instant::now();
    net.set_link("ops", true);
    conn.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    conn.read_exact(&mut got).expect("the echo after the link is back");
    assert_eq!(&got, b"cut!!");
    eprintln!("the message sent during the cut came back {:?} after restoring the link", t.elapsed());
}

/// A UDP echo server on ADDR PORT (argv 1, 2).
const UDP_ECHO_PY: &str = "import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind((sys.argv[1], int(sys.argv[2])))
while True:
    d, a = s.recvfrom(65536); s.sendto(d, a)
";

/// After its link was cut for 2 s, a host sending a datagram every 5 ms is answered
/// again within 300 ms of the link: the hosts re-resolve their neighbours every 100 ms
/// (`NEIGHBOUR_RETRANS_MS`), not every second as Linux does by default, so a rejoin
/// measured across them is the software's, not the ARP timer's.
#[test]
fn a_host_is_answered_again_within_300_ms_of_its_link_coming_back() {
    need_netns!();
    let net = Net::star(&["hub", "ops"]).unwrap();
    let hub = net.address("hub").to_owned();
    let _echo = net.spawn("hub", "udp-echo", "python3", &["-c", UDP_ECHO_PY, &hub, "7002"]);
    let client = net.run_in("ops", || UdpSocket::bind("0.0.0.0:0").unwrap());
    client.connect((hub.as_str(), 7002)).unwrap();
    client.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
    let answered_within = |client: &UdpSocket, limit: Duration| {
        let start = Instant::now();
        let mut buf = [0u8; 16];
        while start.elapsed() < limit {
            let _ = client.send(b"ping");
            if client.recv(&mut buf).is_ok() {
                return Some(start.elapsed());
            }
        }
        None
    };
    answered_within(&client, Duration::from_secs(10)).expect("the echo answers before the cut");
    net.set_link("ops", false);
    let cut = Instant::now();
    while cut.elapsed() < Duration::from_secs(2) {
        let _ = client.send(b"ping"); // as a component does: it sends into the cut
        std::thread::sleep(Duration::from_millis(5));
    }
    net.set_link("ops", true);
    let back = answered_within(&client, Duration::from_secs(5)).expect("no answer within 5 s of the link");
    eprintln!("answered again {back:?} after the link came back");
    assert!(back <= Duration::from_millis(300), "answered again only {back:?} after the link came back");
}

/// The proxy in the hub (10.77.0.1:7001 → arm's echo) adds its delay across namespaces:
/// a round trip from ops through it takes at least 2 × 30 ms.
#[test]
fn the_delay_proxy_in_the_hub_delays_traffic_between_namespaces() {
    need_netns!();
    let net = Net::star(&["hub", "arm", "ops"]).unwrap();
    let arm = net.address("arm").to_owned();
    let _echo = net.spawn("arm", "echo", "python3", &["-c", ECHO_PY, &arm, "7000"]);
    ping_until_up(&net, "ops", &arm, 7000);
    let listen = format!("{}:7001", net.address("hub"));
    let to = format!("{arm}:7000");
    let (_proxy, addr) =
        start_proxy(net.command("hub", delay_proxy_bin().to_str().unwrap()), "hub-proxy", &["--listen", &listen, "--to", &to, "--delay-ms", "30"]);
    assert_eq!(addr, listen);
    let best = (0..3)
        .map(|_| ping(&net, "ops", net.address("hub"), 7001, Duration::from_secs(10)).unwrap())
        .min()
        .unwrap();
    eprintln!("ops → hub proxy (30 ms) → arm, shortest of 3 round trips: {best:?}");
    assert!(best >= Duration::from_millis(60), "round trip {best:?} < 2 × 30 ms");
}

/// Dropping a Net deletes its namespaces (`ip netns list` no longer names them), also when
/// it drops while the test panics.
#[test]
fn a_dropped_net_leaves_no_namespaces_behind_also_when_the_test_panics() {
    need_netns!();
    let net = Net::star(&["hub", "a", "b"]).unwrap();
    let names: Vec<String> = ["hub", "a", "b"].iter().map(|n| net.namespace(n).to_owned()).collect();
    let listed = list_namespaces();
    assert!(names.iter().all(|n| listed.contains(n)), "{names:?} not all in {listed:?}");
    let t = Instant::now();
    drop(net);
    eprintln!("deleting a star of 3: {:?}", t.elapsed());
    let listed = list_namespaces();
    assert!(names.iter().all(|n| !listed.contains(n)), "left behind: {listed:?}");

    let (tx, rx) = mpsc::channel();
    let panicked = thread::spawn(move || {
        let net = Net::star(&["hub", "a"]).unwrap();
        tx.send([net.namespace("hub").to_owned(), net.namespace("a").to_owned()]).unwrap();
        panic!("a test failing with its Net alive (this panic is expected)");
    })
    .join();
    assert!(panicked.is_err());
    let names = rx.recv().unwrap();
    let listed = list_namespaces();
    assert!(names.iter().all(|n| !listed.contains(n)), "left behind by the panicking thread: {listed:?}");
}

/// A namespace left by a test process that is gone (killed before its Net dropped) is
/// deleted when the next Net is made; one of a live process is kept.
#[test]
fn leftovers_of_a_killed_run_are_removed_when_the_next_net_starts() {
    need_netns!();
    let mut gone = Command::new("true").spawn().unwrap();
    gone.wait().unwrap();
    let stale = format!("{PREFIX}{}-0-hub", gone.id());
    let live = format!("{PREFIX}{}-999999-kept", std::process::id());
    for ns in [&stale, &live] {
        assert!(Command::new("ip").args(["netns", "add", ns]).status().unwrap().success());
    }
    let net = Net::star(&["hub", "a"]).unwrap();
    let listed = list_namespaces();
    let _ = Command::new("ip").args(["netns", "delete", &live]).status();
    let _ = Command::new("ip").args(["netns", "delete", &stale]).stderr(Stdio::null()).status();
    assert!(!listed.contains(&stale), "{stale} survived Net::star");
    assert!(listed.contains(&live), "{live} (this process) was removed");
    drop(net);
}
