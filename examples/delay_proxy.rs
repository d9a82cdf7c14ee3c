//! A userspace TCP or UDP proxy adding a fixed one-way delay, for tests across network
//! namespaces where no netem is available (tests/common/netns.rs, tests/netns.rs).
//!
//! `delay_proxy [--udp] --listen ADDR:PORT --to ADDR:PORT --delay-ms D [--max-seconds S]`
//!
//! With `--udp` (QUIC, the secure profile's transport, runs over UDP): every datagram
//! from a new client address gets an upstream socket of its own; datagrams go both ways,
//! each sent D ms after it was received, in order. A server that is not up yet (its
//! "port unreachable" comes back) does not end a client's way back: clients retry.
//!
//! Accepts connections on `--listen`; for each it opens one to `--to` and forwards the
//! bytes both ways, each chunk written D ms after it was read: a reader thread per
//! direction timestamps what it reads into a channel, a writer thread sleeps until each
//! chunk is due. Order is kept and there is no rate limit (at most 1024 chunks wait per
//! direction; a reader only blocks when its writer cannot write). An end's close (FIN)
//! is passed on D ms later like the data before it; a reset or a failed write closes both
//! sides at once. Once listening it prints `listening on ADDR:PORT` (the bound address, so
//! `--listen 127.0.0.1:0` works) on stdout. Exits 0 on SIGTERM or SIGINT, and after S
//! seconds if `--max-seconds` is given (so a forgotten proxy stops by itself).

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::process::exit;
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

const USAGE: &str = "usage: delay_proxy [--udp] --listen ADDR:PORT --to ADDR:PORT --delay-ms D [--max-seconds S]
Forwards every TCP connection accepted on --listen to --to, both ways, each chunk D ms
after it was read (fixed one-way delay, order kept, no rate limit); with --udp, every
datagram, per client address. Prints `listening on ADDR:PORT` once bound. Exits 0 on
SIGTERM/SIGINT or after S seconds.";

/// Chunks waiting in one direction before its reader blocks.
const IN_FLIGHT: usize = 1024;

struct Args {
    udp: bool,
    listen: String,
    to: SocketAddr,
    delay: Duration,
    max: Option<Duration>,
}

fn parse(argv: &[String]) -> Result<Args, String> {
    let (mut listen, mut to, mut delay, mut max, mut udp) = (None, None, None, None, false);
    let mut it = argv.iter();
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--listen" => listen = Some(value()?.clone()),
            "--udp" => udp = true,
            "--to" => {
                let v = value()?;
                let addr = v.to_socket_addrs().map_err(|e| format!("--to {v}: {e}"))?.next();
                to = Some(addr.ok_or_else(|| format!("--to {v}: no address"))?);
            }
            "--delay-ms" => {
                let v = value()?;
                let ms: f64 = v.parse().map_err(|_| format!("--delay-ms {v}: not a number"))?;
                if !(ms >= 0.0) || !ms.is_finite() {
                    return Err(format!("--delay-ms {v}: must be ≥ 0"));
                }
                delay = Some(Duration::from_secs_f64(ms / 1000.0));
            }
            "--max-seconds" => {
                let v = value()?;
                let s: f64 = v.parse().map_err(|_| format!("--max-seconds {v}: not a number"))?;
                if !(s > 0.0) || !s.is_finite() {
                    return Err(format!("--max-seconds {v}: must be > 0"));
                }
                max = Some(Duration::from_secs_f64(s));
            }
            other => return Err(format!("unknown argument {other:?}")),
        }
    }
    Ok(Args { udp, listen: listen.ok_or("--listen is required")?, to: to.ok_or("--to is required")?, delay: delay.ok_or("--delay-ms is required")?, max })
}

fn main() {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    if argv.iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return;
    }
    let args = parse(&argv).unwrap_or_else(|e| {
        eprintln!("delay_proxy: {e}\n{USAGE}");
        exit(2)
    });
    ctrlc::set_handler(|| exit(0)).unwrap_or_else(|e| {
        eprintln!("delay_proxy: cannot handle signals: {e}");
        exit(1)
    });
    if let Some(max) = args.max {
        thread::spawn(move || {
            thread::sleep(max);
            eprintln!("delay_proxy: --max-seconds {} reached, exiting", max.as_secs_f64());
            exit(0)
        });
    }
    if args.udp {
        udp_proxy(&args);
    }
    let listener = TcpListener::bind(&args.listen).unwrap_or_else(|e| {
        eprintln!("delay_proxy: cannot listen on {}: {e}", args.listen);
        exit(1)
    });
    let bound = listener.local_addr().expect("local address");
    println!("listening on {bound}");
    let _ = std::io::stdout().flush();
    for client in listener.incoming() {
        match client {
            Ok(client) => {
                let (to, delay) = (args.to, args.delay);
                thread::spawn(move || connect(client, to, delay));
            }
            Err(e) => eprintln!("delay_proxy: accept: {e}"),
        }
    }
}

/// Opens the upstream connection for `client` and starts both directions.
fn connect(client: TcpStream, to: SocketAddr, delay: Duration) {
    let peer = client.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| "?".into());
    let upstream = match TcpStream::connect_timeout(&to, Duration::from_secs(5)) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("delay_proxy: {peer}: cannot connect to {to}: {e}");
            return; // dropping `client` closes it
        }
    };
    eprintln!("delay_proxy: {peer} → {to} open");
    let _ = client.set_nodelay(true);
    let _ = upstream.set_nodelay(true);
    let (c2, u2) = (clone(&client), clone(&upstream));
    let (Some(c2), Some(u2)) = (c2, u2) else { return };
    let forth = thread::spawn(move || direction(client, u2, delay));
    direction(upstream, c2, delay);
    let _ = forth.join();
    eprintln!("delay_proxy: {peer} → {to} closed");
}

fn clone(s: &TcpStream) -> Option<TcpStream> {
    s.try_clone().map_err(|e| eprintln!("delay_proxy: {e}")).ok()
}

/// What the reader hands the writer: bytes, or the end of the stream (EOF: pass the FIN
/// on; a read error such as a reset: close both sides).
enum Chunk {
    Data(Vec<u8>),
    End { error: bool },
}

/// Forwards `from` → `to` with the delay: reads here, writes in a second thread.
fn direction(mut from: TcpStream, mut to: TcpStream, delay: Duration) {
    let (tx, rx) = mpsc::sync_channel::<(Instant, Chunk)>(IN_FLIGHT);
    let from2 = clone(&from);
    let writer = thread::spawn(move || {
        for (due, chunk) in rx {
            let wait = due.saturating_duration_since(Instant::now());
            if !wait.is_zero() {
                thread::sleep(wait);
            }
            match chunk {
                Chunk::Data(bytes) => {
                    if to.write_all(&bytes).is_err() {
                        break; // the receiving end is gone: close both sides
                    }
                }
                Chunk::End { error: false } => {
                    let _ = to.shutdown(Shutdown::Write);
                    return;
                }
                Chunk::End { error: true } => break,
            }
        }
        let _ = to.shutdown(Shutdown::Both);
        if let Some(f) = from2 {
            let _ = f.shutdown(Shutdown::Both);
        }
    });
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let end = match from.read(&mut buf) {
            Ok(0) => Chunk::End { error: false },
            Ok(n) => {
                if tx.send((Instant::now() + delay, Chunk::Data(buf[..n].to_vec()))).is_err() {
                    break; // the writer stopped
                }
                continue;
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(_) => Chunk::End { error: true },
        };
        let _ = tx.send((Instant::now() + delay, end));
        break;
    }
    drop(tx);
    let _ = writer.join();
}

/// The UDP proxy: runs until the process exits.
fn udp_proxy(args: &Args) -> ! {
    let listen = UdpSocket::bind(&args.listen).unwrap_or_else(|e| {
        eprintln!("delay_proxy: cannot bind {}: {e}", args.listen);
        exit(1)
    });
    println!("listening on {}", listen.local_addr().expect("local address"));
    let _ = std::io::stdout().flush();
    // Client → upstream: one writer thread delays every datagram to its client's socket.
    let (to_upstream, due) = mpsc::channel::<(Instant, Vec<u8>, std::sync::Arc<UdpSocket>)>();
    let delay = args.delay;
    thread::spawn(move || {
        for (at, bytes, socket) in due {
            sleep_until(at);
            let _ = socket.send(&bytes);
        }
    });
    let listen = std::sync::Arc::new(listen);
    let mut upstreams: std::collections::HashMap<SocketAddr, std::sync::Arc<UdpSocket>> = std::collections::HashMap::new();
    let mut buf = vec![0u8; 65536];
    loop {
        let (n, client) = match listen.recv_from(&mut buf) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("delay_proxy: recv: {e}");
                continue;
            }
        };
        let socket = match upstreams.get(&client) {
            Some(s) => s.clone(),
            None => {
                let Some(socket) = UdpSocket::bind("0.0.0.0:0")
                    .and_then(|s| s.connect(args.to).map(|()| s))
                    .map_err(|e| eprintln!("delay_proxy: {client}: {e}"))
                    .ok()
                else {
                    continue;
                };
                let socket = std::sync::Arc::new(socket);
                eprintln!("delay_proxy: {client} → {} (udp)", args.to);
                // Upstream → client, delayed the same way.
                let (back, listen, up) = (client, listen.clone(), socket.clone());
                let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
                thread::spawn(move || {
                    for (at, bytes) in rx {
                        sleep_until(at);
                        let _ = listen.send_to(&bytes, back);
                    }
                });
                thread::spawn(move || {
                    let mut buf = vec![0u8; 65536];
                    loop {
                        match up.recv(&mut buf) {
                            Ok(n) => {
                                if tx.send((Instant::now() + delay, buf[..n].to_vec())).is_err() {
                                    break;
                                }
                            }
                            // An ICMP "port unreachable" for an earlier datagram (the server
                            // was not up yet) surfaces here on a connected socket; the
                            // client will retry, so keep its way back open.
                            Err(e) if matches!(e.kind(), std::io::ErrorKind::ConnectionRefused | std::io::ErrorKind::Interrupted) => {}
                            Err(e) => {
                                eprintln!("delay_proxy: {back} (udp): {e}");
                                break;
                            }
                        }
                    }
                });
                upstreams.insert(client, socket.clone());
                socket
            }
        };
        let _ = to_upstream.send((Instant::now() + delay, buf[..n].to_vec(), socket));
    }
}

fn sleep_until(at: Instant) {
    let now = Instant::now();
    if at > now {
        thread::sleep(at - now);
    }
}
