//! The bus between real zenoh sessions through a real `strata router` process on loopback.

use std::sync::mpsc;
use std::time::{Duration, Instant};
use strata_bus::Role;
use strata_schemas::{Command as CommandMsg, DecodeError, Model, Pose};

mod common;

use common::Set;

fn wait_for<T>(rx: &mpsc::Receiver<T>, what: &str) -> T {
    rx.recv_timeout(Duration::from_secs(10)).unwrap_or_else(|_| panic!("no {what} within 10 s"))
}

/// Publishes until the subscriber answers: a fresh subscription takes a moment to reach
/// the publisher through the router.
fn put_until_received<T>(put: impl Fn(), rx: &mpsc::Receiver<T>, what: &str) -> T {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        put();
        if let Ok(v) = rx.recv_timeout(Duration::from_millis(50)) {
            return v;
        }
        assert!(Instant::now() < deadline, "no {what} within 10 s");
    }
}

#[test]
fn a_command_crosses_the_router_intact_and_garbage_arrives_as_an_error() {
    let router = Set::start("bus");
    let (a, b) = (router.client(), router.client());
    let (tx, rx) = mpsc::channel();
    let _sub = b.subscribe::<CommandMsg, _>(&b.keys().command(), move |r| tx.send(r).unwrap()).unwrap();
    let publisher = a.publisher::<CommandMsg>(&a.keys().command()).unwrap();
    let sent = CommandMsg { seq: 42, q_v: vec![0.1, -0.2, 0.3], qdot_v: vec![1e-3, 0.0, -1e-3], combiner_id: "main".into() };
    let got = put_until_received(|| publisher.put(&sent).unwrap(), &rx, "command");
    assert_eq!(got.key, "strata/lwr/command");
    assert_eq!(got.message.unwrap(), sent);
    while rx.try_recv().is_ok() {}
    // This build's header (version, then kind 3 = Contribution) on the Command key.
    let [v0, v1] = strata_schemas::SCHEMA_VERSION.to_le_bytes();
    publisher.put_raw(vec![v0, v1, 3, 0xff]).unwrap();
    let bad = wait_for(&rx, "malformed payload");
    assert!(matches!(bad.message, Err(DecodeError::WrongKind { .. })), "{:?}", bad.message);
}

#[test]
fn liveliness_reports_tokens_appearing_and_leaving_with_their_session() {
    let router = Set::start("bus");
    let watcher = router.client();
    let (tx, rx) = mpsc::channel();
    let _watch = watcher.watch_alive(Some(Role::Task), move |l| tx.send(l).unwrap()).unwrap();
    let component = router.client();
    let token = component.alive_token(Role::Task, "wrench_x").unwrap();
    let up = wait_for(&rx, "token");
    assert_eq!((up.role, up.id.as_str(), up.alive), (Role::Task, "wrench_x", true));
    drop(token);
    let down = wait_for(&rx, "token withdrawal");
    assert_eq!((down.id.as_str(), down.alive), ("wrench_x", false));
    // A token dies with its session too.
    let _second = component.alive_token(Role::Task, "circle").unwrap();
    assert!(wait_for(&rx, "second token").alive);
    drop(_second);
    drop(component);
    assert!(!wait_for(&rx, "closed session").alive);
    // Other roles are not reported to a task watcher.
    let other = router.client();
    let _combiner = other.alive_token(Role::Combiner, "main").unwrap();
    assert!(rx.recv_timeout(Duration::from_millis(500)).is_err());
}

#[test]
fn a_watcher_started_late_sees_the_components_already_alive() {
    let router = Set::start("bus");
    let component = router.client();
    let _token = component.alive_token(Role::Hardware, "lwr-sim").unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let watcher = router.client();
    let (tx, rx) = mpsc::channel();
    let _watch = watcher.watch_alive(None, move |l| tx.send(l).unwrap()).unwrap();
    let seen = wait_for(&rx, "history");
    assert_eq!((seen.role, seen.id.as_str(), seen.alive), (Role::Hardware, "lwr-sim", true));
}

#[test]
fn the_model_queryable_answers_a_query() {
    let router = Set::start("bus");
    let hardware = router.client();
    let model = Model {
        robot: "lwr".into(),
        urdf: "<robot name='x'/>".into(),
        base_link: "lwr_base_link".into(),
        tool_link: "lwr_tool_link".into(),
        joint_names: vec!["j1".into()],
        base_pose: Pose { position: [0.0; 3], orientation: [0.0, 0.0, 0.0, 1.0] },
        stiffness: vec![400.0],
        damping: vec![20.0],
        rate_hz: 500.0,
    };
    let served = model.clone();
    let _service = hardware.serve(&hardware.keys().model(), move || served.clone()).unwrap();
    let client = router.client();
    let deadline = Instant::now() + Duration::from_secs(10);
    let answer = loop {
        if let Some(answer) = client.query::<Model>(&client.keys().model(), Duration::from_millis(500)).unwrap() {
            break answer;
        }
        assert!(Instant::now() < deadline, "no reply to the model query");
    };
    assert_eq!(answer.unwrap(), model);
}

/// The mesh topology of `strata run` (and the cycle benchmark's `--mesh`): a peer that
/// listens, a peer linked to it and to the router, and a plain client of the router.
#[test]
fn peers_linked_directly_get_every_sample_once_in_order_and_keep_going_without_the_router() {
    use strata_bus::{Bus, BusOptions, SessionMode};
    let mut set = Set::start("bus-mesh");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let direct = format!("tcp/127.0.0.1:{port}");
    let peer = |connect: Vec<String>, listen: Vec<String>| {
        Bus::open(&BusOptions { connect, listen, ..BusOptions::new("lwr", SessionMode::Peer) }).expect("peer session")
    };
    let hardware = peer(vec![set.endpoint.clone()], vec![direct.clone()]);
    let task = peer(vec![set.endpoint.clone(), direct.clone()], Vec::new());
    let observer = set.client();
    let (ttx, trx) = mpsc::channel();
    let (otx, orx) = mpsc::channel();
    let key = hardware.keys().command();
    let _t = task.subscribe::<CommandMsg, _>(&key, move |r| ttx.send(r.message.unwrap().seq).unwrap()).unwrap();
    let _o = observer
        .subscribe::<CommandMsg, _>(&key, move |r| otx.send(r.message.unwrap().seq).unwrap())
        .unwrap();
    let publisher = hardware.publisher::<CommandMsg>(&key).unwrap();
    let command = |seq| CommandMsg { seq, q_v: vec![0.0; 7], qdot_v: vec![0.0; 7], combiner_id: "main".into() };
    // Both subscriptions reached the publisher once a sample gets to each.
    put_until_received(|| publisher.put(&command(0)).unwrap(), &trx, "a first sample at the linked peer");
    put_until_received(|| publisher.put(&command(0)).unwrap(), &orx, "a first sample at the router's client");
    std::thread::sleep(Duration::from_millis(200));
    while trx.try_recv().is_ok() || orx.try_recv().is_ok() {}
    for seq in 1..=200 {
        publisher.put(&command(seq)).unwrap();
        std::thread::sleep(Duration::from_micros(500));
    }
    let collect = |rx: &mpsc::Receiver<u64>| {
        let mut got = Vec::new();
        while let Ok(seq) = rx.recv_timeout(Duration::from_millis(500)) {
            got.push(seq);
        }
        got
    };
    let expected: Vec<u64> = (1..=200).collect();
    assert_eq!(collect(&trx), expected, "the linked peer: every sample once, in order (no second copy through the router)");
    assert_eq!(collect(&orx), expected, "the router's client: every sample once, in order");
    // Without the router the direct link still carries the samples.
    set.router.signal("KILL");
    set.router.wait_exit(Duration::from_secs(5));
    std::thread::sleep(Duration::from_millis(300));
    while trx.try_recv().is_ok() {}
    for seq in 1000..1050 {
        publisher.put(&command(seq)).unwrap();
        std::thread::sleep(Duration::from_micros(500));
    }
    assert_eq!(collect(&trx), (1000..1050).collect::<Vec<_>>(), "the direct link works on its own");
}

#[test]
fn a_component_whose_listen_port_is_taken_goes_on_through_the_router() {
    let set = Set::start("bus-taken");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let busy = format!("tcp/127.0.0.1:{}", taken.local_addr().unwrap().port());
    let args = strata_runtime::BusArgs {
        robot: "lwr".into(),
        zenoh: None,
        connect: vec![set.endpoint.clone()],
        listen: vec![busy],
        rt_priority: None,
        cpus: None,
        security: Default::default(),
    };
    let component = args.open_as(&strata_runtime::Identity::Task("t".into())).expect("opens without the direct link");
    let other = set.client();
    let (tx, rx) = mpsc::channel();
    let _sub = other
        .subscribe::<CommandMsg, _>(&other.keys().command(), move |r| tx.send(r.message.unwrap().seq).unwrap())
        .unwrap();
    let publisher = component.publisher::<CommandMsg>(&component.keys().command()).unwrap();
    let got = put_until_received(
        || {
            publisher
                .put(&CommandMsg { seq: 5, q_v: vec![0.0], qdot_v: vec![0.0], combiner_id: "main".into() })
                .unwrap()
        },
        &rx,
        "a sample through the router",
    );
    assert_eq!(got, 5);
}

#[test]
fn closing_a_session_withdraws_its_tokens() {
    let router = Set::start("bus-close");
    let watcher = router.client();
    let (tx, rx) = mpsc::channel();
    let _watch = watcher.watch_alive(Some(Role::Estimator), move |l| tx.send(l).unwrap()).unwrap();
    let component = router.client();
    let _token = component.alive_token(Role::Estimator, "door").unwrap();
    assert!(wait_for(&rx, "token").alive);
    component.close().expect("closes");
    let gone = wait_for(&rx, "withdrawal at close");
    assert_eq!((gone.id.as_str(), gone.alive), ("door", false), "the token is withdrawn by the close, though not dropped");
}

/// A client whose router went away and came back on the same endpoint is back within a
/// second of the router (strata-bus: client retries every 100–300 ms; zenoh's own, 1 s
/// doubling up to 4 s, would take 1–3 s): a watcher sees the component's token again.
#[test]
fn clients_are_back_within_a_second_of_their_router_restarting() {
    let mut set = Set::start("bus-restart");
    let watcher = set.client();
    let (tx, rx) = mpsc::channel();
    let _watch = watcher.watch_alive(Some(Role::Task), move |l| tx.send(l).unwrap()).unwrap();
    let component = set.client();
    let _token = component.alive_token(Role::Task, "t").unwrap();
    assert!(wait_for(&rx, "token").alive);
    let _ = set.router.child.kill();
    let _ = set.router.child.wait();
    assert!(!wait_for(&rx, "the token gone with the router").alive);
    std::thread::sleep(Duration::from_secs(1)); // both clients retry into nothing
    let port: u16 = set.endpoint.rsplit(':').next().unwrap().parse().unwrap();
    set.router = common::Proc::spawn(&set.dir, "router-again", &["router", "--listen", &set.endpoint]);
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "the router did not come back on {}", set.endpoint);
        std::thread::sleep(Duration::from_millis(5));
    }
    let listening = Instant::now();
    let back = rx.recv_timeout(Duration::from_secs(10)).expect("the token never came back");
    assert!(back.alive && back.id == "t", "{back:?}");
    let after = listening.elapsed();
    eprintln!("the token was seen again {after:?} after the router listened");
    assert!(after <= Duration::from_secs(1), "clients back only {after:?} after their router");
}
