//! The last stage of a frame: the control gate's verdict published as carla_msgs control and a Twist, and the
//! lifecycle's switch that lets plans through (active) or gives a final brake and then silence.
use super::clock::*;
use super::params::Dynamic;
use super::msgs::*;
use super::recorder::{Cause, Taps};
use super::safety::{Command, Fault, Gate, Planned};
use super::state::{lock, Shared};
use ros2_client::dds::Publisher;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How long the node keeps braking after SIGINT / SIGTERM before it exits.
pub(super) const SHUTDOWN_GRACE: Duration = Duration::from_millis(500);

/// The control outputs and the gate that decides them. Only this publishes the control and the Twist.
pub(super) struct ControlOut {
    pub(super) gate: Mutex<Gate>,
    pub(super) vehicle_control: Publisher<CarlaEgoVehicleControl>,
    pub(super) cmd_vel: Publisher<Twist>,
    pub(super) base: String,
    pub(super) clock: Arc<NodeClock>,
    /// The lifecycle's active state: only then do plans reach the control.
    pub(super) active: std::sync::atomic::AtomicBool,
    /// Counts activations, so that the inference thread can start each one afresh.
    pub(super) activations: std::sync::atomic::AtomicU64,
    /// After a deactivate or a shutdown: brake until then, then leave the control to whoever takes it.
    pub(super) brake_until: Mutex<Option<std::time::Instant>>,
    /// A plan has driven since the activation: from then on a fault's brake is a hard case for the recorder.
    pub(super) drove: std::sync::atomic::AtomicBool,
    pub(super) taps: Option<Arc<Taps>>,
}

impl ControlOut {
    pub(super) fn publish(&self, c: &Command, stamp: Time) {
        let header = Header { stamp, frame_id: self.base.clone() };
        let control = CarlaEgoVehicleControl { header, throttle: c.throttle, steer: c.steer, brake: c.brake, reverse: c.reverse, ..Default::default() };
        let twist = Twist { linear: Vector3 { x: c.linear_x, ..Default::default() }, angular: Vector3 { z: c.angular_z, ..Default::default() } };
        // The recorder's copies are serialized after the control is out.
        let recorded = self.taps.as_ref().map(|t| (t, control.clone(), twist.clone()));
        if let Err(e) = self.vehicle_control.publish(control) {
            log::debug!("vehicle_control publish: {e:?}");
        }
        let _ = self.cmd_vel.publish(twist);
        if let Some((t, control, twist)) = recorded {
            t.out("control", &control);
            t.out("cmd_vel", &twist);
        }
    }

    /// Decide under the gate's lock and publish: a just-offered plan's command (stamped with its sensor stamp, as
    /// the simulator bridge expects) or a brake (stamped now). Records the fault for diagnostics.
    pub(super) fn apply(&self, g: &Gate, sh: &Shared, dy: &Dynamic, trigger: Trigger) {
        if !self.is_active() {
            // Not planning: the final brake for its window after a deactivate or shutdown, then silence, so that a
            // fallback controller a manager switches to is not fought by a stream of brakes.
            if lock(&self.brake_until).is_some_and(|t| std::time::Instant::now() < t) {
                self.publish(&Command::BRAKE, self.clock.now());
            }
            lock(&sh.stats).fault = None;
            return;
        }
        let now = sh.now();
        let stale = sh.stale_inputs(dy.input_timeout_s);
        let verdict = g.decide(now, dy.plan_timeout_s, &stale, sh.activity(), sh.valid_since());
        match (&verdict, trigger) {
            (Ok(c), Trigger::Plan(stamp)) => {
                self.publish(c, stamp);
                self.drove.store(true, std::sync::atomic::Ordering::Relaxed);
            }
            (Ok(_), _) => {} // the control loop's check of a fresh plan: it went out when it was made
            (Err(_), _) => self.publish(&Command::BRAKE, self.clock.now()),
        }
        let mut s = lock(&sh.stats);
        match verdict {
            Ok(_) => s.fault = None,
            Err(f) => {
                // The fail-safe's first brake after driving is a hard case (not the wait for a first plan, nor a
                // shutdown).
                if let (None, Some(t)) = (&s.fault, &self.taps) {
                    if self.drove.load(std::sync::atomic::Ordering::Relaxed) && !matches!(f, Fault::NoPlanYet | Fault::ShuttingDown) {
                        t.rec.trigger(t.now_ns(), Cause::Failsafe(f.kind()));
                    }
                }
                if trigger == Trigger::Tick {
                    s.failsafe_ticks += 1;
                    *s.brakes_by_fault.entry(f.kind()).or_default() += 1;
                }
                s.fault = Some(f.to_string());
            }
        }
    }

    pub(super) fn on_plan(&self, sh: &Shared, dy: &Dynamic, p: Planned, stamp: Time) {
        let mut g = lock(&self.gate);
        g.on_plan(p);
        self.apply(&g, sh, dy, Trigger::Plan(stamp));
    }

    pub(super) fn on_failure(&self, sh: &Shared, dy: &Dynamic, why: String) {
        let mut g = lock(&self.gate);
        g.on_failure(why);
        self.apply(&g, sh, dy, Trigger::Failure);
    }

    /// The control loop's check, every period.
    pub(super) fn tick(&self, sh: &Shared, dy: &Dynamic) {
        let g = lock(&self.gate);
        self.apply(&g, sh, dy, Trigger::Tick);
    }

    pub(super) fn is_active(&self) -> bool {
        self.active.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Start passing plans to the control, from a fresh gate: no plan from before counts.
    pub(super) fn activate(&self) {
        let mut g = lock(&self.gate);
        *g = Gate::default();
        *lock(&self.brake_until) = None;
        self.drove.store(false, std::sync::atomic::Ordering::Relaxed);
        self.activations.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.active.store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// Stop passing plans: a brake at once and from every control tick for `brake_for`, then nothing.
    pub(super) fn deactivate(&self, brake_for: Duration) {
        let mut g = lock(&self.gate);
        g.shut_down();
        self.active.store(false, std::sync::atomic::Ordering::SeqCst);
        *lock(&self.brake_until) = Some(std::time::Instant::now() + brake_for);
        self.publish(&Command::BRAKE, self.clock.now());
    }

    pub(super) fn plan_age(&self, now: f64) -> Option<f64> {
        lock(&self.gate).newest_sensor_at().map(|t| now - t)
    }
}

/// Why the gate is asked: a finished plan (with its sensor stamp), a failed frame, or the control loop's period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Trigger {
    Plan(Time),
    Failure,
    Tick,
}

/// What the inference thread, the control loop and the diagnostics share.
pub(super) struct Loops {
    pub(super) shared: Arc<Shared>,
    pub(super) control: Arc<ControlOut>,
    pub(super) dynamic: Arc<Mutex<Dynamic>>,
}
