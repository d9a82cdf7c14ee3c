//! Experiment: zenoh round trip between two sessions in this process, direct (peer to
//! peer) or through a router session, against a raw TCP round trip as the floor.
use std::io::{Read, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((p / 100.0) * (v.len() - 1) as f64).round() as usize]
}

fn cfg(mode: &str, listen: &[&str], connect: &[&str], ll: bool) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", &format!("\"{mode}\"")).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("listen/endpoints", &serde_json::to_string(listen).unwrap()).unwrap();
    c.insert_json5("connect/endpoints", &serde_json::to_string(connect).unwrap()).unwrap();
    if ll {
        c.insert_json5("transport/unicast/lowlatency", "true").unwrap();
        c.insert_json5("transport/unicast/qos/enabled", "false").unwrap();
    }
    c
}

fn zenoh_rtt(label: &str, a: zenoh::Session, b: zenoh::Session, n: usize) {
    let payload = vec![7u8; 1151];
    let pong = b.declare_publisher("x/pong").express(true).wait().unwrap();
    let _bs = b
        .declare_subscriber("x/ping")
        .callback(move |s| {
            pong.put(s.payload().clone()).wait().unwrap();
        })
        .wait()
        .unwrap();
    let (tx, rx) = mpsc::channel();
    let _as = a
        .declare_subscriber("x/pong")
        .callback(move |_s| {
            let _ = tx.send(Instant::now());
        })
        .wait()
        .unwrap();
    let ping = a.declare_publisher("x/ping").express(true).wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let mut v = Vec::new();
    for i in 0..n {
        std::thread::sleep(Duration::from_micros(1500));
        let t = Instant::now();
        ping.put(payload.clone()).wait().unwrap();
        if let Ok(at) = rx.recv_timeout(Duration::from_millis(200)) {
            if i > 10 {
                v.push(at.duration_since(t).as_secs_f64() * 1e6);
            }
        }
    }
    println!("{label:40} n {} p50 {:.0} p90 {:.0} p99 {:.0} µs", v.len(), pct(&mut v, 50.0), pct(&mut v, 90.0), pct(&mut v, 99.0));
}

fn count_deliveries(ll: bool) {
    // Router R; peer A listens and connects to R; peer B connects to A and to R.
    let r = zenoh::open(cfg("router", &["tcp/127.0.0.1:17510"], &[], ll)).wait().unwrap();
    let a = zenoh::open(cfg("peer", &["tcp/127.0.0.1:17511"], &["tcp/127.0.0.1:17510"], ll)).wait().unwrap();
    let b = zenoh::open(cfg("peer", &["tcp/127.0.0.1:17512"], &["tcp/127.0.0.1:17511", "tcp/127.0.0.1:17510"], ll))
        .wait()
        .unwrap();
    let c = zenoh::open(cfg("client", &[], &["tcp/127.0.0.1:17510"], ll)).wait().unwrap();
    let nb = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let nc = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (nb2, nc2) = (nb.clone(), nc.clone());
    let _sb = b
        .declare_subscriber("y/x")
        .callback(move |_| {
            nb2.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        })
        .wait()
        .unwrap();
    let _sc = c
        .declare_subscriber("y/x")
        .callback(move |_| {
            nc2.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    let p = a.declare_publisher("y/x").express(true).wait().unwrap();
    for _ in 0..100 {
        p.put(vec![1u8; 10]).wait().unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(500));
    println!(
        "mesh: 100 puts by peer A: peer B (linked to A and R) got {}, client C (on R) got {}",
        nb.load(std::sync::atomic::Ordering::SeqCst),
        nc.load(std::sync::atomic::Ordering::SeqCst)
    );
    drop((a, b, c, r));
}

fn main() {
    if std::env::args().nth(1).as_deref() == Some("meshrtt") {
        let r = zenoh::open(cfg("router", &["tcp/127.0.0.1:17520"], &[], false)).wait().unwrap();
        let a = zenoh::open(cfg("peer", &["tcp/127.0.0.1:17521"], &["tcp/127.0.0.1:17520"], false)).wait().unwrap();
        let b = zenoh::open(cfg("peer", &[], &["tcp/127.0.0.1:17521", "tcp/127.0.0.1:17520"], false))
            .wait()
            .unwrap();
        zenoh_rtt("peers linked directly + router", a, b, 2000);
        let a = zenoh::open(cfg("client", &[], &["tcp/127.0.0.1:17520"], false)).wait().unwrap();
        let b = zenoh::open(cfg("client", &[], &["tcp/127.0.0.1:17520"], false)).wait().unwrap();
        zenoh_rtt("clients via router", a, b, 2000);
        drop(r);
        return;
    }
    if std::env::args().nth(1).as_deref() == Some("mesh") {
        count_deliveries(false);
        return;
    }
    let n: usize = std::env::args().nth(1).map_or(2000, |s| s.parse().unwrap());
    // Raw TCP floor.
    {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = l.local_addr().unwrap().port();
        std::thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            s.set_nodelay(true).unwrap();
            let mut buf = vec![0u8; 1151];
            while s.read_exact(&mut buf).is_ok() {
                s.write_all(&buf).unwrap();
            }
        });
        let mut c = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        c.set_nodelay(true).unwrap();
        let mut buf = vec![0u8; 1151];
        let mut v = Vec::new();
        for _ in 0..n {
            std::thread::sleep(Duration::from_micros(1500));
            let t = Instant::now();
            c.write_all(&buf).unwrap();
            c.read_exact(&mut buf).unwrap();
            v.push(t.elapsed().as_secs_f64() * 1e6);
        }
        println!("{:40} n {} p50 {:.0} p90 {:.0} p99 {:.0} µs", "raw tcp (threads)", v.len(), pct(&mut v, 50.0), pct(&mut v, 90.0), pct(&mut v, 99.0));
    }
    for ll in [false, true] {
        let sfx = if ll { " lowlatency" } else { "" };
        let a = zenoh::open(cfg("peer", &["tcp/127.0.0.1:17501"], &[], ll)).wait().unwrap();
        let b = zenoh::open(cfg("peer", &[], &["tcp/127.0.0.1:17501"], ll)).wait().unwrap();
        zenoh_rtt(&format!("peer↔peer direct{sfx}"), a, b, n);
        std::thread::sleep(Duration::from_millis(300));
        let port = if ll { 17503 } else { 17502 };
        let ep = format!("tcp/127.0.0.1:{port}");
        let r = zenoh::open(cfg("router", &[&ep], &[], ll)).wait().unwrap();
        let a = zenoh::open(cfg("client", &[], &[&ep], ll)).wait().unwrap();
        let b = zenoh::open(cfg("client", &[], &[&ep], ll)).wait().unwrap();
        zenoh_rtt(&format!("client→router→client{sfx}"), a, b, n);
        drop(r);
    }
}
