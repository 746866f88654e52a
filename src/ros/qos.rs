//! The node's QoS profiles: sensor subscriptions, the control output, and reliable outputs and services.
use super::topics::QosKind;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::QosProfile;
use std::time::Duration;

/// Sensor subscriptions: best-effort (matches both reliable and best-effort publishers), keep-last 5 (SensorDataQoS).
pub(super) const SENSOR_QOS: QosProfile = QosProfile::subscription_default().history(History::KeepLast { depth: 5 });

/// Control: reliable (carla-ros-bridge and rclpy subscribe reliably), keep-last 1 (only the newest command
/// matters), and a short blocking bound so that a stalled control subscriber delays the control loop by at most
/// that much.
pub(super) const CONTROL_QOS: QosProfile = QosProfile::publisher_default()
    .reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(5)) })
    .history(History::KeepLast { depth: 1 });

pub(super) fn reliable(depth: usize) -> QosProfile {
    QosProfile::publisher_default().reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(20)) }).history(History::KeepLast { depth })
}

/// The profile of a [`QosKind`] from the topic table.
pub(super) fn profile(k: QosKind) -> QosProfile {
    match k {
        QosKind::Sensor => SENSOR_QOS,
        QosKind::Control => CONTROL_QOS,
        QosKind::Reliable(n) => reliable(n),
        QosKind::Latched => reliable(1).durability(Durability::TransientLocal),
        QosKind::LatchedDepth(n) => reliable(n).durability(Durability::TransientLocal),
        QosKind::Rosout => super::logging::ROSOUT_QOS,
        QosKind::ParameterEvents => reliable(1000),
    }
}
