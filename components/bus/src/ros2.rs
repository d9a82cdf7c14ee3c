//! The zenoh side of Strata's ROS 2 face: publishers whose every put carries an
//! attachment, and plain liveliness tokens. What the keys, tokens, attachments and
//! payloads contain is strata-ros2's (the rmw_zenoh conventions); this module only puts
//! them on the bus.
//!
//! A transient-local topic (`/robot_description`) is published through zenoh-ext's
//! AdvancedPublisher with a cache of `depth` samples and publisher detection, which is
//! what rmw_zenoh's transient-local subscribers (zenoh-ext AdvancedSubscribers with
//! history and late-publisher detection) query: a node that starts after the sample was
//! put still gets it. Samples are numbered per publisher (sample-miss detection), which
//! needs no timestamping in the session (a timestamped cache would).

use crate::{zenoh_error, AliveToken, Bus, BusError};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;
use zenoh_ext::{AdvancedPublisher, AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig};

enum Inner {
    Volatile(zenoh::pubsub::Publisher<'static>),
    TransientLocal(AdvancedPublisher<'static>),
}

/// A publisher of CDR payloads on one ROS 2 data key; see [`Bus::ros_publisher`].
pub struct RosPublisher {
    inner: Inner,
}

impl RosPublisher {
    /// Puts `payload` with `attachment`. Never blocks: under congestion a sample is
    /// dropped (ROS 2 tools want the newest state, and the cycle must not wait on them).
    pub fn put(&self, payload: Vec<u8>, attachment: Vec<u8>) -> Result<(), BusError> {
        match &self.inner {
            Inner::Volatile(p) => p.put(payload).attachment(attachment).wait(),
            Inner::TransientLocal(p) => p.put(payload).attachment(attachment).wait(),
        }
        .map_err(zenoh_error)
    }
}

impl Bus {
    /// A publisher on the ROS 2 data key `key`: volatile, or transient local keeping the
    /// last `transient_local_depth` samples for late joiners. Data priority, below the
    /// control cycle's real-time samples, and dropping rather than blocking.
    pub fn ros_publisher(&self, key: &str, transient_local_depth: Option<usize>) -> Result<RosPublisher, BusError> {
        let builder = self
            .session
            .declare_publisher(key.to_owned())
            .priority(Priority::Data)
            .congestion_control(CongestionControl::Drop)
            .encoding(zenoh::bytes::Encoding::APPLICATION_CDR);
        let inner = match transient_local_depth {
            None => Inner::Volatile(builder.wait().map_err(zenoh_error)?),
            Some(depth) => Inner::TransientLocal(
                builder
                    .cache(CacheConfig::default().max_samples(depth.max(1)))
                    .sample_miss_detection(MissDetectionConfig::default())
                    .publisher_detection()
                    .wait()
                    .map_err(zenoh_error)?,
            ),
        };
        Ok(RosPublisher { inner })
    }

    /// Declares a liveliness token on `key` as it is (the ROS 2 graph's `@ros2_lv/…`
    /// tokens), withdrawn when dropped or when the process dies.
    pub fn raw_token(&self, key: &str) -> Result<AliveToken, BusError> {
        let token = self.session.liveliness().declare_token(key.to_owned()).wait().map_err(zenoh_error)?;
        Ok(AliveToken { _token: token })
    }

    /// This session's zenoh id, as zenoh prints it (and rmw_zenoh puts it in tokens).
    pub fn zid(&self) -> String {
        self.session.zid().to_string()
    }
}
