//! The control gate: the one place a control command is decided. A planned command goes out only while the plan
//! is fresh (its sensor data younger than `plan_timeout_s`), no inference error stands, every required input is
//! fresh and the node is not shutting down; anything else is a full brake with a named cause. The inference
//! thread offers each plan to the gate, and the control loop asks it every period, so a planner that stalls, hangs,
//! dies or fails turns into a brake within one control period of the deadline.
//!
//! Pure logic on explicit monotonic times, so that the state machine can be tested without DDS or a clock.
use std::fmt;

/// Monotonic seconds (the node's `Shared::now`).
pub type Mono = f64;

/// A control command in both of the node's output forms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    pub throttle: f32,
    pub steer: f32,
    pub brake: f32,
    /// Reverse gear: the creep rule's back-off.
    pub reverse: bool,
    /// Twist: forward speed (m/s) and yaw rate (rad/s, REP-103).
    pub linear_x: f64,
    pub angular_z: f64,
}

impl Command {
    /// Throttle 0, brake 1, steer 0, Twist zero.
    pub const BRAKE: Command = Command { throttle: 0.0, steer: 0.0, brake: 1.0, reverse: false, linear_x: 0.0, angular_z: 0.0 };

    pub fn is_full_brake(&self) -> bool {
        *self == Self::BRAKE
    }
}

/// A command planned from one paired sensor frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    pub command: Command,
    /// When the frame's sensor pair was complete (monotonic): the plan's age counts from here, so a plan computed
    /// on old data is stale the moment it is done.
    pub sensor_at: Mono,
}

/// Why the gate brakes.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    NoPlanYet,
    /// The newest plan is older than the deadline; `busy_s` is how long the inference thread has been inside one
    /// frame (None when it is idle, waiting for sensors), `alive` whether it still runs.
    PlanStale { age_s: f64, timeout_s: f64, busy_s: Option<f64>, alive: bool },
    InferenceFailed(String),
    /// The plan was made on inputs from before a /clock reset (sim time went back or became unreadable).
    PlanBeforeClockReset,
    InputsStale(Vec<&'static str>),
    ShuttingDown,
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Fault::NoPlanYet => write!(f, "no plan yet"),
            Fault::PlanStale { age_s, timeout_s, busy_s, alive } => {
                write!(f, "plan stale: {age_s:.3} s old (deadline {timeout_s:.3} s)")?;
                match (alive, busy_s) {
                    (false, _) => write!(f, "; the inference thread has exited"),
                    (true, Some(b)) => write!(f, "; inference busy on one frame for {b:.3} s"),
                    (true, None) => write!(f, "; no new sensor frame to plan on"),
                }
            }
            Fault::InferenceFailed(e) => write!(f, "inference failed: {e}"),
            Fault::PlanBeforeClockReset => write!(f, "the plan predates a /clock reset"),
            Fault::InputsStale(v) => write!(f, "stale or missing input: {}", v.join(", ")),
            Fault::ShuttingDown => write!(f, "shutting down"),
        }
    }
}

impl Fault {
    /// A short stable name for counters.
    pub fn kind(&self) -> &'static str {
        match self {
            Fault::NoPlanYet => "no_plan",
            Fault::PlanStale { .. } => "plan_stale",
            Fault::InferenceFailed(_) => "inference_failed",
            Fault::PlanBeforeClockReset => "clock_reset",
            Fault::InputsStale(_) => "inputs_stale",
            Fault::ShuttingDown => "shutdown",
        }
    }
}

/// What the inference thread is doing, for the stale-plan diagnosis.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InferenceActivity {
    pub busy_since: Option<Mono>,
    pub exited: bool,
}

#[derive(Debug, Default)]
pub struct Gate {
    newest: Option<Planned>,
    failure: Option<String>,
    shutdown: bool,
}

impl Gate {
    /// A plan finished. It clears an earlier inference failure (recovery), but it still has to pass the deadline.
    pub fn on_plan(&mut self, p: Planned) {
        self.newest = Some(p);
        self.failure = None;
    }

    /// A frame failed: brake until a plan succeeds again.
    pub fn on_failure(&mut self, why: String) {
        self.failure = Some(why);
    }

    /// From now on only brakes.
    pub fn shut_down(&mut self) {
        self.shutdown = true;
    }

    pub fn newest_sensor_at(&self) -> Option<Mono> {
        self.newest.as_ref().map(|p| p.sensor_at)
    }

    /// The command to apply at `now`: the newest plan's, or a brake and its cause. `stale_inputs` are the required
    /// inputs that are missing or older than their timeout; inputs from before `valid_since` do not count.
    pub fn decide(&self, now: Mono, plan_timeout_s: f64, stale_inputs: &[&'static str], activity: InferenceActivity, valid_since: Mono) -> Result<Command, Fault> {
        if self.shutdown {
            return Err(Fault::ShuttingDown);
        }
        if let Some(e) = &self.failure {
            return Err(Fault::InferenceFailed(e.clone()));
        }
        let Some(p) = &self.newest else {
            return Err(Fault::NoPlanYet);
        };
        let age_s = now - p.sensor_at;
        // `!(age <= t)` so that a NaN age (which cannot happen with a monotonic clock) still brakes.
        if !(age_s <= plan_timeout_s) {
            let busy_s = activity.busy_since.map(|t| now - t);
            return Err(Fault::PlanStale { age_s, timeout_s: plan_timeout_s, busy_s, alive: !activity.exited });
        }
        if p.sensor_at < valid_since {
            return Err(Fault::PlanBeforeClockReset);
        }
        if !stale_inputs.is_empty() {
            return Err(Fault::InputsStale(stale_inputs.to_vec()));
        }
        Ok(p.command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DRIVE: Command = Command { throttle: 0.5, steer: 0.1, brake: 0.0, reverse: false, linear_x: 3.0, angular_z: 0.05 };
    const IDLE: InferenceActivity = InferenceActivity { busy_since: None, exited: false };

    #[test]
    fn brakes_before_the_first_plan_and_after_the_deadline() {
        let mut g = Gate::default();
        assert_eq!(g.decide(0.0, 0.3, &[], IDLE, f64::NEG_INFINITY), Err(Fault::NoPlanYet));
        // Binary fractions, so that the ages are exact.
        g.on_plan(Planned { command: DRIVE, sensor_at: 10.0 });
        assert_eq!(g.decide(10.25, 0.25, &[], IDLE, f64::NEG_INFINITY), Ok(DRIVE), "exactly at the deadline is still fresh");
        let busy = InferenceActivity { busy_since: Some(10.125), exited: false };
        match g.decide(10.375, 0.25, &[], busy, f64::NEG_INFINITY) {
            Err(Fault::PlanStale { age_s, busy_s: Some(b), alive: true, .. }) => {
                assert_eq!((age_s, b), (0.375, 0.25));
            }
            other => panic!("{other:?}"),
        }
        let dead = InferenceActivity { busy_since: None, exited: true };
        let e = g.decide(11.0, 0.3, &[], dead, f64::NEG_INFINITY).unwrap_err();
        assert!(e.to_string().contains("exited"), "{e}");
        // A plan whose sensor data is already old when it is done is stale at once.
        g.on_plan(Planned { command: DRIVE, sensor_at: 9.0 });
        assert_eq!(g.decide(11.0, 0.3, &[], IDLE, f64::NEG_INFINITY).unwrap_err().kind(), "plan_stale");
    }

    #[test]
    fn failure_holds_until_a_plan_succeeds_and_shutdown_is_final() {
        let mut g = Gate::default();
        g.on_plan(Planned { command: DRIVE, sensor_at: 1.0 });
        g.on_failure("boom".into());
        assert_eq!(g.decide(1.0, 0.3, &[], IDLE, f64::NEG_INFINITY), Err(Fault::InferenceFailed("boom".into())));
        g.on_plan(Planned { command: DRIVE, sensor_at: 1.1 });
        assert_eq!(g.decide(1.1, 0.3, &[], IDLE, f64::NEG_INFINITY), Ok(DRIVE));
        assert_eq!(g.decide(1.1, 0.3, &["lidar"], IDLE, f64::NEG_INFINITY), Err(Fault::InputsStale(vec!["lidar"])));
        g.shut_down();
        g.on_plan(Planned { command: DRIVE, sensor_at: 1.2 });
        assert_eq!(g.decide(1.2, 0.3, &[], IDLE, f64::NEG_INFINITY), Err(Fault::ShuttingDown));
        assert!(Command::BRAKE.is_full_brake() && !DRIVE.is_full_brake());
        let mut g = Gate::default();
        g.on_plan(Planned { command: DRIVE, sensor_at: 5.0 });
        assert_eq!(g.decide(5.1, 0.3, &[], IDLE, 5.05), Err(Fault::PlanBeforeClockReset));
        assert_eq!(g.decide(5.1, 0.3, &[], IDLE, 5.0), Ok(DRIVE));
    }
}
