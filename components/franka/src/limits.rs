//! Franka's bounds on a commanded joint position stream, as the robot checks them every
//! millisecond (libfranka's `rate_limiting.h` and `joint_velocity_limits.h`).
//!
//! The robot differentiates the commanded positions q_c by backward differences at its
//! 1 ms cycle and aborts the motion (a reflex) when, on any joint,
//! - q_c leaves the joint's position range,
//! - the velocity Δq_c/Δt leaves the position-based envelope
//!   `[−min(v_max, max(0, −v_off + √(2·d·(q − q_lower)))), min(v_max, max(0, −v_off + √(2·d·(q_upper − q))))]`
//!   (FR3, protocol v10: v_max, v_off and d per joint from the robot's URDF,
//!   `<limit velocity>` and `<position_based_velocity_limits velocity_offset deceleration_limit>`),
//! - the acceleration Δ²q_c/Δt² exceeds q̈_max, or the jerk Δ³q_c/Δt³ exceeds the jerk bound.
//!
//! libfranka ≥ 0.10 gives the FR3 q̈_max = 10 rad/s² and jerk 5 000 rad/s³ on every joint;
//! the older tables (the Panda's, libfranka 0.9) are q̇ 2.175 rad/s on joints 1–4 and
//! 2.61 on 5–7, q̈ 15 / 7.5 / 10 / 12.5 / 15 / 20 / 20 rad/s², jerk 7 500 / 3 750 / 5 000 /
//! 6 250 / 7 500 / 10 000 / 10 000 rad/s³. Strata takes the smaller of the two per joint,
//! so one set of bounds is safe for either robot, and commands a fraction `margin` of it.

use strata_core::JointLimits;

/// The Panda's (libfranka 0.9) joint velocity bound, rad/s.
pub const PANDA_MAX_VELOCITY: [f64; 7] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];
/// The Panda's (libfranka 0.9) joint acceleration bound, rad/s².
pub const PANDA_MAX_ACCELERATION: [f64; 7] = [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0];
/// The Panda's (libfranka 0.9) joint jerk bound, rad/s³.
pub const PANDA_MAX_JERK: [f64; 7] = [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0];
/// The FR3's joint acceleration bound (libfranka ≥ 0.10, every joint), rad/s².
pub const FR3_MAX_ACCELERATION: f64 = 10.0;
/// The FR3's joint jerk bound (libfranka ≥ 0.10, every joint), rad/s³.
pub const FR3_MAX_JERK: f64 = 5000.0;

/// How far inside the envelope's dead stretch a set point stays from a position limit, rad.
const KEEP_OFF_RAD: f64 = 0.02;

/// Per joint: the bounds the adapter keeps its 1 kHz set points within (already scaled by
/// the margin, except the position range).
#[derive(Debug, Clone, PartialEq)]
pub struct MotionLimits {
    /// Position range, rad.
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    /// |q̇| bound, rad/s.
    pub max_velocity: Vec<f64>,
    /// The position-based envelope's offset v_off, rad/s (0 where the URDF gives none).
    pub velocity_offset: Vec<f64>,
    /// The position-based envelope's deceleration d, rad/s² (∞ where the URDF gives none).
    pub deceleration: Vec<f64>,
    /// |q̈| bound, rad/s².
    pub max_acceleration: Vec<f64>,
    /// |q⃛| bound, rad/s³.
    pub max_jerk: Vec<f64>,
}

/// `<position_based_velocity_limits velocity_offset=".." deceleration_limit=".."/>` of each
/// named joint in a URDF text, in the order of `joints` (None for a joint without one).
/// urdf-rs skips elements it does not know, so this one is read from the text.
pub fn position_based_velocity_limits(urdf: &str, joints: &[String]) -> Result<Vec<Option<(f64, f64)>>, String> {
    joints
        .iter()
        .map(|name| {
            let open = format!("<joint name=\"{name}\"");
            let Some(start) = urdf.find(&open) else { return Ok(None) };
            let body = &urdf[start..];
            let body = &body[..body.find("</joint>").unwrap_or(body.len())];
            let Some(at) = body.find("<position_based_velocity_limits") else { return Ok(None) };
            let element = &body[at..];
            let element = &element[..element.find('>').unwrap_or(element.len())];
            let attribute = |key: &str| -> Result<f64, String> {
                let tag = format!("{key}=\"");
                let from = element
                    .find(&tag)
                    .ok_or_else(|| format!("joint {name}: position_based_velocity_limits has no {key}"))?
                    + tag.len();
                let value = &element[from..];
                let value = &value[..value.find('"').unwrap_or(value.len())];
                value
                    .trim()
                    .parse::<f64>()
                    .map_err(|_| format!("joint {name}: position_based_velocity_limits {key}=\"{value}\" is not a number"))
            };
            let (offset, deceleration) = (attribute("velocity_offset")?, attribute("deceleration_limit")?);
            if !(offset >= 0.0 && offset.is_finite() && deceleration > 0.0 && deceleration.is_finite()) {
                return Err(format!(
                    "joint {name}: position_based_velocity_limits velocity_offset {offset}, deceleration_limit {deceleration} (need ≥ 0 and > 0)"
                ));
            }
            Ok(Some((offset, deceleration)))
        })
        .collect()
}

impl MotionLimits {
    /// The bounds for a 7-joint Franka arm: position range and velocity cap from its URDF
    /// (`joints`, `urdf`), the smaller of the FR3's and the Panda's tables for velocity,
    /// acceleration and jerk, all but the position range scaled by `margin` ∈ (0, 1].
    pub fn franka(joints: &[JointLimits], envelope: &[Option<(f64, f64)>], margin: f64) -> Result<Self, String> {
        if joints.len() != 7 || envelope.len() != 7 {
            return Err(format!("a Franka arm has 7 joints; the robot's URDF gives {} joints and {} envelopes", joints.len(), envelope.len()));
        }
        if !(margin > 0.0 && margin <= 1.0) {
            return Err(format!("margin {margin} must be in (0, 1]"));
        }
        let mut limits = MotionLimits {
            lower: Vec::new(),
            upper: Vec::new(),
            max_velocity: Vec::new(),
            velocity_offset: Vec::new(),
            deceleration: Vec::new(),
            max_acceleration: Vec::new(),
            max_jerk: Vec::new(),
        };
        for (j, lim) in joints.iter().enumerate() {
            if !(lim.lower.is_finite() && lim.upper.is_finite() && lim.lower < lim.upper) {
                return Err(format!("joint {}: position range [{}, {}] is not a finite interval", j + 1, lim.lower, lim.upper));
            }
            let (offset, deceleration) = envelope[j].unwrap_or((0.0, f64::INFINITY));
            let keep_off = if deceleration.is_finite() { offset * offset / (2.0 * margin * deceleration) + KEEP_OFF_RAD } else { 0.0 };
            if lim.upper - lim.lower <= 2.0 * keep_off {
                return Err(format!(
                    "joint {}: range [{}, {}] leaves no room inside its velocity envelope ({keep_off:.3} rad at each end)",
                    j + 1,
                    lim.lower,
                    lim.upper
                ));
            }
            limits.lower.push(lim.lower);
            limits.upper.push(lim.upper);
            limits.max_velocity.push(margin * PANDA_MAX_VELOCITY[j].min(lim.velocity));
            limits.velocity_offset.push(offset);
            limits.deceleration.push(margin * deceleration);
            limits.max_acceleration.push(margin * PANDA_MAX_ACCELERATION[j].min(FR3_MAX_ACCELERATION));
            limits.max_jerk.push(margin * PANDA_MAX_JERK[j].min(FR3_MAX_JERK));
        }
        Ok(limits)
    }

    /// Number of joints.
    pub fn len(&self) -> usize {
        self.lower.len()
    }

    /// Whether there are no joints.
    pub fn is_empty(&self) -> bool {
        self.lower.is_empty()
    }

    /// The positions joint `j`'s set point is kept within: the position range less, at
    /// each end, the stretch where the envelope allows no motion towards the limit
    /// (v_off²/(2d)) and 0.02 rad.
    pub fn target_range(&self, j: usize) -> (f64, f64) {
        let keep_off = if self.deceleration[j].is_finite() { self.velocity_offset[j].powi(2) / (2.0 * self.deceleration[j]) + KEEP_OFF_RAD } else { 0.0 };
        (self.lower[j] + keep_off, self.upper[j] - keep_off)
    }

    /// The velocity range joint `j` may be commanded at position `q`: the cap, narrowed by
    /// the position-based envelope near either end of the range (libfranka's
    /// `getUpperJointVelocityLimits` / `getLowerJointVelocityLimits`).
    pub fn velocity_range(&self, j: usize, q: f64) -> (f64, f64) {
        let (vmax, off, d) = (self.max_velocity[j], self.velocity_offset[j], self.deceleration[j]);
        let envelope = |distance: f64| if d.is_finite() { (-off + (2.0 * d * distance.max(0.0)).sqrt()).max(0.0) } else { f64::INFINITY };
        (-vmax.min(envelope(q - self.lower[j])), vmax.min(envelope(self.upper[j] - q)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const URDF: &str = r#"<robot name="r"><joint name="joint1" type="revolute"><limit lower="-2.75" upper="2.75" velocity="2.62"/>
        <position_based_velocity_limits deceleration_limit="6.0" velocity_offset="0.30"/></joint>
        <joint name="joint2" type="revolute"><limit lower="-1" upper="1" velocity="2.62"/></joint></robot>"#;

    #[test]
    fn the_envelope_is_read_per_joint_and_a_joint_without_one_has_none() {
        let got = position_based_velocity_limits(URDF, &["joint1".into(), "joint2".into(), "nope".into()]).unwrap();
        assert_eq!(got, vec![Some((0.30, 6.0)), None, None]);
        let bad = URDF.replace("6.0", "fast");
        assert!(position_based_velocity_limits(&bad, &["joint1".into()])
            .unwrap_err()
            .contains("deceleration_limit=\"fast\""));
    }

    fn seven() -> Vec<JointLimits> {
        (0..7).map(|_| JointLimits { lower: -2.0, upper: 2.0, velocity: 2.62, effort: 87.0 }).collect()
    }

    #[test]
    fn the_bounds_are_the_smaller_table_times_the_margin() {
        let l = MotionLimits::franka(&seven(), &[None; 7], 0.5).unwrap();
        assert_eq!(l.max_velocity[0], 0.5 * 2.175);
        assert_eq!(l.max_velocity[6], 0.5 * 2.61);
        assert_eq!(l.max_acceleration[1], 0.5 * 7.5);
        assert_eq!(l.max_acceleration[5], 0.5 * 10.0);
        assert_eq!(l.max_jerk[1], 0.5 * 3750.0);
        assert_eq!(l.max_jerk[0], 0.5 * 5000.0);
        assert!(MotionLimits::franka(&seven()[..6], &[None; 6], 0.5).is_err());
        assert!(MotionLimits::franka(&seven(), &[None; 7], 0.0).is_err());
    }

    #[test]
    fn the_velocity_range_closes_towards_a_position_limit_as_libfranka_computes_it() {
        let mut env = [None; 7];
        env[0] = Some((0.3, 6.0));
        let l = MotionLimits::franka(&seven(), &env, 1.0).unwrap();
        // Mid-range: the cap.
        assert_eq!(l.velocity_range(0, 0.0), (-2.175, 2.175));
        // 0.01 rad below the upper limit: −0.3 + √(2·6·0.01) = 0.0464 towards it.
        let (lo, hi) = l.velocity_range(0, 1.99);
        assert!((hi - (-0.3 + (0.12f64).sqrt())).abs() < 1e-12 && lo == -2.175);
        // At the limit nothing more towards it.
        assert_eq!(l.velocity_range(0, 2.0).1, 0.0);
        // A joint without an envelope is capped only.
        assert_eq!(l.velocity_range(1, 1.999), (-2.175, 2.175));
    }
}
