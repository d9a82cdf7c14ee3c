//! `DIR/recording.mcap`: every sample on `strata/{robot}/**` during a run, in MCAP
//! (<https://mcap.dev>), which Foxglove Studio, the `mcap` CLI and the `mcap` Python and
//! Rust libraries open.
//!
//! Two channels per key:
//! - `strata/{robot}/…` (the key itself): the payload bytes exactly as sent, message
//!   encoding `strata-bincode`, schema named after the message (`strata.State`, …) with
//!   encoding `strata-bincode-v{SCHEMA_VERSION}`; the byte layout is schemas/README.md, and
//!   `schemas/python/` decodes it. This is the faithful record (replayable, bit-exact).
//! - `json/strata/{robot}/…`: the same message decoded and written as JSON (message
//!   encoding `json`, a `jsonschema` schema), which Foxglove plots without any plugin —
//!   e.g. `json/strata/lwr/truth.contacts[0].force[0]`.
//!
//! The hardware's Model (URDF, tool link, K, D) is served by a queryable, not published:
//! the launcher asks for it once the first State has come and records the answer on
//! `strata/{robot}/model` like any sample, so a recording says which robot it is of.
//!
//! And, with `json` and `raw` alike, what Foxglove's 3D panel needs: the ROS 2 channels
//! `/robot_description`, `/tf`, `/joint_states` ([`crate::record_ros`]), the arm's own
//! shapes on `/robot` ([`crate::scene3d::robot_update`], once, from the Model) and, for a
//! simulated set, the scene in 3D: `/scene`, Foxglove's
//! `foxglove.SceneUpdate` in JSON (schema encoding `jsonschema`), one message per
//! [`crate::scene3d::SCENE_PERIOD_S`] (50 ms) of simulated time at most, made from the
//! Truth samples in the writer thread: every object at its pose and the contact forces
//! as arrows ([`crate::scene3d`]; [`SceneChannel`]).
//!
//! Log time is the launcher's receive time (ns since the Unix epoch); the simulated time
//! is in every message's `time` field. Samples reach the writer thread through a bounded
//! queue: when it is full the sample is dropped and counted (never blocking the bus
//! callback, so recording cannot stall the control loop).

use crate::scene3d;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use strata_lwr_sim::visual::SceneShape;
use strata_schemas::{decode, Kind, Message, HEADER_LEN, SCHEMA_VERSION};

/// Samples the queue holds before new ones are dropped (a few seconds of a lockstep run).
pub const QUEUE: usize = 1 << 15;

/// Message encoding of the raw channels.
pub const RAW_ENCODING: &str = "strata-bincode";
/// Topic prefix of the JSON channels.
pub const JSON_PREFIX: &str = "json/";

enum Item {
    Sample { key: String, payload: Vec<u8>, log_time: u64 },
    Stop,
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Summary {
    pub path: PathBuf,
    /// Samples written (each on its raw channel, and on its JSON channel when it decoded).
    pub messages: u64,
    /// Samples dropped because the writer fell behind.
    pub dropped: u64,
    /// Messages per channel: the raw and JSON channels of the bus's samples, and the
    /// channels derived from them (`/tf`, `/joint_states`, `/robot_description`, `/scene`).
    pub per_topic: BTreeMap<String, u64>,
}

/// A running recording; see the module docs.
pub struct Recorder {
    tx: SyncSender<Item>,
    dropped: Arc<AtomicU64>,
    thread: JoinHandle<Result<Summary, String>>,
}

impl Recorder {
    /// Creates `path` (so that an unwritable directory shows before the run) and starts
    /// the writer thread; `metadata` goes into an MCAP metadata record named `strata`.
    /// `scene`: the set's scene shapes (a simulated set), for `/scene`.
    pub fn create(path: &Path, json: bool, metadata: BTreeMap<String, String>, scene: Option<Vec<SceneShape>>) -> Result<Recorder, String> {
        let file = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            // zstd at its fastest level: JSON shrinks ~10×, at little CPU.
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1)
            .profile("strata")
            .create(BufWriter::new(file))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        writer
            .write_metadata(&mcap::records::Metadata { name: "strata".into(), metadata })
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let (tx, rx) = sync_channel(QUEUE);
        let p = path.to_owned();
        let scene = scene.map(SceneChannel::new);
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || write_all(writer, rx, json, scene, p))
            .map_err(|e| format!("cannot start the recorder thread: {e}"))?;
        Ok(Recorder { tx, dropped: Arc::new(AtomicU64::new(0)), thread })
    }

    /// Where [`crate::observe::subscribe`] hands every sample: queues, never blocks.
    pub fn sink(&self) -> impl Fn(&str, Vec<u8>, u64) + Send + Sync + 'static {
        let tx = self.tx.clone();
        let dropped = self.dropped.clone();
        move |key, payload, log_time| {
            if let Err(TrySendError::Full(_)) = tx.try_send(Item::Sample { key: key.to_owned(), payload, log_time }) {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Records one sample that did not come through [`Recorder::sink`] (the Model's
    /// answer), logged now.
    pub fn record(&self, key: &str, payload: Vec<u8>) {
        (self.sink())(key, payload, strata_bus::unix_time_ns());
    }

    /// Writes what is queued, the summary section and closes the file.
    pub fn finish(self) -> Result<Summary, String> {
        // A blocking send: Stop comes after every queued sample.
        let _ = self.tx.send(Item::Stop);
        let mut s = self.thread.join().map_err(|_| "the recorder thread panicked".to_owned())??;
        s.dropped = self.dropped.load(Ordering::Relaxed);
        Ok(s)
    }
}

fn kind_of(payload: &[u8]) -> Option<Kind> {
    if payload.len() < HEADER_LEN || u16::from_le_bytes([payload[0], payload[1]]) != SCHEMA_VERSION {
        return None;
    }
    Kind::from_byte(payload[2])
}

fn to_json<M: Message>(payload: &[u8]) -> Option<Vec<u8>> {
    serde_json::to_vec(&decode::<M>(payload).ok()?).ok()
}

/// The payload decoded and written as JSON, if it is a message of this schema version.
pub fn json_of(payload: &[u8]) -> Option<(Kind, Vec<u8>)> {
    use strata_schemas::*;
    let kind = kind_of(payload)?;
    let json = match kind {
        Kind::State => to_json::<State>(payload),
        Kind::Command => to_json::<Command>(payload),
        Kind::Contribution => to_json::<Contribution>(payload),
        Kind::Constraint => to_json::<Constraint>(payload),
        Kind::Status => to_json::<Status>(payload),
        Kind::Truth => to_json::<Truth>(payload),
        Kind::Model => to_json::<Model>(payload),
        Kind::TaskErrors => to_json::<TaskErrors>(payload),
    }?;
    Some((kind, json))
}

struct Channels {
    /// topic → (channel id, next sequence number).
    ids: BTreeMap<String, (u16, u32)>,
    schemas: BTreeMap<(String, bool), u16>,
}

type W = mcap::Writer<BufWriter<File>>;

impl Channels {
    fn schema(&mut self, w: &mut W, kind: Option<Kind>, json: bool) -> mcap::McapResult<u16> {
        let name = format!("strata.{}", kind.map(|k| k.name()).unwrap_or("Unknown"));
        if let Some(id) = self.schemas.get(&(name.clone(), json)) {
            return Ok(*id);
        }
        let id = if json {
            let schema =
                serde_json::json!({"title": name, "type": "object", "description": "a strata message decoded from strata-bincode (schemas/README.md)"});
            w.add_schema(&name, "jsonschema", schema.to_string().as_bytes())?
        } else {
            let note = format!("strata wire format v{SCHEMA_VERSION}: 3-byte header (u16 LE version, u8 kind) + bincode 2 legacy body; see schemas/README.md");
            w.add_schema(&name, &format!("strata-bincode-v{SCHEMA_VERSION}"), note.as_bytes())?
        };
        self.schemas.insert((name, json), id);
        Ok(id)
    }

    /// The next message on `topic`'s channel, which exists.
    fn put(&mut self, w: &mut W, topic: &str, log_time: u64, data: &[u8]) -> mcap::McapResult<()> {
        let e = self.ids.get_mut(topic).expect("the channel was added");
        let header = mcap::records::MessageHeader { channel_id: e.0, sequence: e.1, log_time, publish_time: log_time };
        e.1 = e.1.wrapping_add(1);
        w.write_to_known_channel(&header, data)
    }

    /// A message on a channel derived from the bus's samples (crate::record_ros,
    /// crate::scene3d): its schema `schema.0` with encoding `schema.1` and text
    /// `schema.2()` (made only when first needed), message encoding `encoding`.
    fn write_derived(
        &mut self,
        w: &mut W,
        topic: &str,
        schema: (&str, &str, &dyn Fn() -> String),
        encoding: &str,
        log_time: u64,
        data: &[u8],
    ) -> mcap::McapResult<()> {
        if !self.ids.contains_key(topic) {
            let key = (schema.0.to_owned(), encoding == "json");
            let schema_id = match self.schemas.get(&key) {
                Some(id) => *id,
                None => {
                    let id = w.add_schema(schema.0, schema.1, schema.2().as_bytes())?;
                    self.schemas.insert(key, id);
                    id
                }
            };
            let id = w.add_channel(schema_id, topic, encoding, &BTreeMap::new())?;
            self.ids.insert(topic.to_owned(), (id, 0));
        }
        self.put(w, topic, log_time, data)
    }

    /// A ROS 2 message on its channel: message encoding `cdr`, schema `ros2msg`.
    fn write_ros(&mut self, w: &mut W, sample: &crate::record_ros::RosSample, log_time: u64) -> mcap::McapResult<()> {
        let text = || crate::record_ros::schema(sample.type_name);
        self.write_derived(w, sample.topic, (sample.type_name, "ros2msg", &text), "cdr", log_time, &sample.cdr)
    }

    /// A foxglove.SceneUpdate in JSON on `topic` (`/scene`, `/robot`: crate::scene3d).
    fn write_foxglove(&mut self, w: &mut W, topic: &str, log_time: u64, data: &[u8]) -> mcap::McapResult<()> {
        let text = || scene3d::SCENE_UPDATE_SCHEMA.to_owned();
        self.write_derived(w, topic, (scene3d::SCENE_SCHEMA_NAME, "jsonschema", &text), "json", log_time, data)
    }

    fn write(&mut self, w: &mut W, topic: &str, kind: Option<Kind>, json: bool, log_time: u64, data: &[u8]) -> mcap::McapResult<()> {
        if !self.ids.contains_key(topic) {
            let schema = self.schema(w, kind, json)?;
            let encoding = if json { "json" } else { RAW_ENCODING };
            let id = w.add_channel(schema, topic, encoding, &BTreeMap::new())?;
            self.ids.insert(topic.to_owned(), (id, 0));
        }
        self.put(w, topic, log_time, data)
    }
}

/// The last part of the key a message of `kind` comes on (docs/ARCHITECTURE.md §3).
fn own_key(kind: Kind) -> &'static str {
    match kind {
        Kind::State => "state",
        Kind::Truth => "truth",
        Kind::Model => "model",
        Kind::Command => "command",
        Kind::Status => "status",
        Kind::TaskErrors => "task_errors",
        // Keyed by their ids; no derived channel takes them.
        Kind::Contribution | Kind::Constraint => "",
    }
}

fn write_all(mut w: W, rx: Receiver<Item>, json: bool, mut scene: Option<SceneChannel>, path: PathBuf) -> Result<Summary, String> {
    let err = |e: mcap::McapError| format!("{}: {e}", path.display());
    let mut ch = Channels { ids: BTreeMap::new(), schemas: BTreeMap::new() };
    let mut messages = 0;
    let mut ros = crate::record_ros::RosChannels::default();
    // Ends on Stop, or when every sender is gone.
    while let Ok(Item::Sample { key, payload, log_time }) = rx.recv() {
        let kind = kind_of(&payload);
        ch.write(&mut w, &key, kind, false, log_time, &payload).map_err(err)?;
        // The derived channels take a message only from its own key (a State on
        // strata/{robot}/state, …): another peer's sample of that kind elsewhere is
        // recorded as it came, and nothing more.
        let own = |k: Kind| key.rsplit('/').next() == Some(own_key(k));
        if let Some(k) = kind.filter(|&k| own(k)) {
            for s in ros.on_sample(k, &payload, log_time) {
                ch.write_ros(&mut w, &s, log_time).map_err(err)?;
            }
        }
        if json {
            if let Some((kind, j)) = json_of(&payload) {
                ch.write(&mut w, &format!("{JSON_PREFIX}{key}"), Some(kind), true, log_time, &j).map_err(err)?;
            }
        }
        if let Some(update) = scene
            .as_mut()
            .filter(|_| kind == Some(Kind::Truth) && own(Kind::Truth))
            .and_then(|sc| sc.on_truth(&payload, log_time))
        {
            ch.write_foxglove(&mut w, scene3d::SCENE_TOPIC, log_time, &update).map_err(err)?;
        }
        if kind == Some(Kind::Model) && own(Kind::Model) {
            match decode::<strata_schemas::Model>(&payload)
                .map_err(|e| e.to_string())
                .and_then(|m| scene3d::robot_update(&m, log_time))
            {
                Ok(update) => ch
                    .write_foxglove(&mut w, scene3d::ROBOT_TOPIC, log_time, &serde_json::to_vec(&update).expect("JSON of a Value"))
                    .map_err(err)?,
                Err(e) => eprintln!("strata run: recording: no {} channel: {e}", scene3d::ROBOT_TOPIC),
            }
        }
        messages += 1;
    }
    w.finish().map_err(err)?;
    let per_topic = ch.ids.iter().map(|(t, (_, n))| (t.clone(), *n as u64)).collect();
    Ok(Summary { path, messages, dropped: 0, per_topic })
}

// ---- `/scene`: the scene in 3D (foxglove.SceneUpdate, JSON) from the Truth samples ----

/// What `/scene` shows: the set's shapes, and when the last update was made.
pub struct SceneChannel {
    shapes: Vec<SceneShape>,
    /// Simulated time of the last update.
    last: Option<f64>,
}

impl SceneChannel {
    pub fn new(shapes: Vec<SceneShape>) -> SceneChannel {
        SceneChannel { shapes, last: None }
    }

    /// A Truth sample (raw bytes, logged at `log_time`): the scene update (JSON) to write
    /// on `/scene` at the same log time, if one is due ([`scene3d::due`]); a Truth that
    /// does not decode gives none.
    fn on_truth(&mut self, payload: &[u8], log_time: u64) -> Option<Vec<u8>> {
        let truth = decode::<strata_schemas::Truth>(payload).ok()?;
        if !scene3d::due(self.last, truth.time) {
            return None;
        }
        self.last = Some(truth.time);
        Some(serde_json::to_vec(&scene3d::scene_update(&self.shapes, &truth, scene3d::FRAME_ID, log_time)).expect("JSON of a Value"))
    }
}
