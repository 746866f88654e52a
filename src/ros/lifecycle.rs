//! rcl_lifecycle's state machine and lifecycle_msgs' Jazzy types, for the node's own lifecycle services
//! (`~/change_state`, `~/get_state`, `~/get_available_states`, `~/get_available_transitions`,
//! `~/get_transition_graph`) and `~/transition_event`. ros2-client has no lifecycle support, so the machine is built
//! here: the same states, transition ids and labels as rcl's default state machine (an interop test compares the
//! graph with rclpy's `LifecycleNode`'s), and the same two events per transition (primary → transition state, then
//! transition state → primary).
use serde::{Deserialize, Serialize};
use std::sync::Mutex;

/// lifecycle_msgs/msg/State ids.
pub mod state {
    pub const UNKNOWN: u8 = 0;
    pub const UNCONFIGURED: u8 = 1;
    pub const INACTIVE: u8 = 2;
    pub const ACTIVE: u8 = 3;
    pub const FINALIZED: u8 = 4;
    pub const CONFIGURING: u8 = 10;
    pub const CLEANINGUP: u8 = 11;
    pub const SHUTTINGDOWN: u8 = 12;
    pub const ACTIVATING: u8 = 13;
    pub const DEACTIVATING: u8 = 14;
    pub const ERRORPROCESSING: u8 = 15;
}

/// lifecycle_msgs/msg/Transition ids.
pub mod transition {
    pub const CONFIGURE: u8 = 1;
    pub const CLEANUP: u8 = 2;
    pub const ACTIVATE: u8 = 3;
    pub const DEACTIVATE: u8 = 4;
    pub const UNCONFIGURED_SHUTDOWN: u8 = 5;
    pub const INACTIVE_SHUTDOWN: u8 = 6;
    pub const ACTIVE_SHUTDOWN: u8 = 7;
}

/// rcl's state labels.
pub fn state_label(id: u8) -> &'static str {
    match id {
        state::UNCONFIGURED => "unconfigured",
        state::INACTIVE => "inactive",
        state::ACTIVE => "active",
        state::FINALIZED => "finalized",
        state::CONFIGURING => "configuring",
        state::CLEANINGUP => "cleaningup",
        state::SHUTTINGDOWN => "shuttingdown",
        state::ACTIVATING => "activating",
        state::DEACTIVATING => "deactivating",
        state::ERRORPROCESSING => "errorprocessing",
        _ => "unknown",
    }
}

/// lifecycle_msgs/msg/State
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LcState {
    pub id: u8,
    pub label: String,
}

impl LcState {
    pub fn of(id: u8) -> Self {
        Self { id, label: state_label(id).into() }
    }
}

/// lifecycle_msgs/msg/Transition
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LcTransition {
    pub id: u8,
    pub label: String,
}

/// lifecycle_msgs/msg/TransitionDescription
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransitionDescription {
    pub transition: LcTransition,
    pub start_state: LcState,
    pub goal_state: LcState,
}

/// lifecycle_msgs/msg/TransitionEvent
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransitionEvent {
    /// Nanoseconds, as rcl stamps it.
    pub timestamp: u64,
    pub transition: LcTransition,
    pub start_state: LcState,
    pub goal_state: LcState,
}

/// lifecycle_msgs/srv/ChangeState request and response.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChangeStateRequest {
    pub transition: LcTransition,
}
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChangeStateResponse {
    pub success: bool,
}

/// The request of GetState, GetAvailableStates and GetAvailableTransitions: an empty message.
pub use super::msgs::EmptyRequest;
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GetStateResponse {
    pub current_state: LcState,
}
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GetAvailableStatesResponse {
    pub available_states: Vec<LcState>,
}
/// GetAvailableTransitions' response; `~/get_transition_graph` has the same type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GetAvailableTransitionsResponse {
    pub available_transitions: Vec<TransitionDescription>,
}

/// How a transition's callback ended (rcl's `CallbackReturn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Success,
    Failure,
    Error,
}

/// rcl's default state machine: (transition id, label, start state, goal state), the requested transitions out of
/// the primary states first, then each transition state's three callback outcomes.
const GRAPH: &[(u8, &str, u8, u8)] = {
    use state::*;
    &[
        (1, "configure", UNCONFIGURED, CONFIGURING),
        (10, "transition_success", CONFIGURING, INACTIVE),
        (11, "transition_failure", CONFIGURING, UNCONFIGURED),
        (12, "transition_error", CONFIGURING, ERRORPROCESSING),
        (2, "cleanup", INACTIVE, CLEANINGUP),
        (20, "transition_success", CLEANINGUP, UNCONFIGURED),
        (21, "transition_failure", CLEANINGUP, INACTIVE),
        (22, "transition_error", CLEANINGUP, ERRORPROCESSING),
        (3, "activate", INACTIVE, ACTIVATING),
        (30, "transition_success", ACTIVATING, ACTIVE),
        (31, "transition_failure", ACTIVATING, INACTIVE),
        (32, "transition_error", ACTIVATING, ERRORPROCESSING),
        (4, "deactivate", ACTIVE, DEACTIVATING),
        (40, "transition_success", DEACTIVATING, INACTIVE),
        (41, "transition_failure", DEACTIVATING, ACTIVE),
        (42, "transition_error", DEACTIVATING, ERRORPROCESSING),
        (5, "shutdown", UNCONFIGURED, SHUTTINGDOWN),
        (6, "shutdown", INACTIVE, SHUTTINGDOWN),
        (7, "shutdown", ACTIVE, SHUTTINGDOWN),
        (50, "transition_success", SHUTTINGDOWN, FINALIZED),
        (51, "transition_failure", SHUTTINGDOWN, FINALIZED),
        (52, "transition_error", SHUTTINGDOWN, ERRORPROCESSING),
        (60, "transition_success", ERRORPROCESSING, UNCONFIGURED),
        (61, "transition_failure", ERRORPROCESSING, FINALIZED),
        (62, "transition_error", ERRORPROCESSING, FINALIZED),
    ]
};

fn describe(&(id, label, start, goal): &(u8, &str, u8, u8)) -> TransitionDescription {
    TransitionDescription { transition: LcTransition { id, label: label.into() }, start_state: LcState::of(start), goal_state: LcState::of(goal) }
}

/// Every transition of the machine (`~/get_transition_graph`).
pub fn transition_graph() -> Vec<TransitionDescription> {
    GRAPH.iter().map(describe).collect()
}

/// Every state (`~/get_available_states`).
pub fn available_states() -> Vec<LcState> {
    use state::*;
    [UNKNOWN, UNCONFIGURED, INACTIVE, ACTIVE, FINALIZED, CONFIGURING, CLEANINGUP, SHUTTINGDOWN, ACTIVATING, DEACTIVATING, ERRORPROCESSING].into_iter().map(LcState::of).collect()
}

/// Why a transition cannot start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refused {
    #[error("no transition `{0}` from state {1}")]
    NotAvailable(String, &'static str),
    #[error("a transition is already under way (state {0})")]
    Busy(&'static str),
}

/// The current state, moved only through the graph.
#[derive(Debug, Clone, PartialEq)]
pub struct Machine {
    current: u8,
}

impl Default for Machine {
    fn default() -> Self {
        Self { current: state::UNCONFIGURED }
    }
}

impl Machine {
    pub fn current(&self) -> u8 {
        self.current
    }

    /// The transitions a client may request now (`~/get_available_transitions`): none while one is under way.
    pub fn available(&self) -> Vec<TransitionDescription> {
        GRAPH.iter().filter(|t| t.0 < 10 && t.2 == self.current).map(describe).collect()
    }

    /// Start the transition a request names: by its label when it has one (as rclcpp looks it up), else by id.
    /// Returns the first event (primary state → transition state); the machine is then in the transition state.
    pub fn begin(&mut self, id: u8, label: &str) -> Result<TransitionDescription, Refused> {
        if self.current >= 10 {
            return Err(Refused::Busy(state_label(self.current)));
        }
        let t = GRAPH
            .iter()
            .find(|t| t.0 < 10 && t.2 == self.current && if label.is_empty() { t.0 == id } else { t.1 == label })
            .ok_or_else(|| Refused::NotAvailable(if label.is_empty() { id.to_string() } else { label.to_string() }, state_label(self.current)))?;
        self.current = t.3;
        Ok(describe(t))
    }

    /// End the transition under way with its callback's outcome; returns the second event.
    pub fn finish(&mut self, outcome: Outcome) -> TransitionDescription {
        let label = match outcome {
            Outcome::Success => "transition_success",
            Outcome::Failure => "transition_failure",
            Outcome::Error => "transition_error",
        };
        let t = GRAPH.iter().find(|t| t.0 >= 10 && t.2 == self.current && t.1 == label).expect("every transition state has the three outcomes");
        self.current = t.3;
        describe(t)
    }

    /// The shutdown transition from the current primary state (5, 6 or 7), if there is one.
    pub fn shutdown_id(&self) -> Option<u8> {
        GRAPH.iter().find(|t| t.1 == "shutdown" && t.2 == self.current).map(|t| t.0)
    }
}

/// The lifecycle state as the diagnostics and the parameter server see it.
#[derive(Default)]
pub struct LifecycleStatus {
    /// The machine itself: its state is what the diagnostics and services report.
    pub machine: Mutex<Machine>,
    pub failure: Mutex<Option<String>>,
}

impl LifecycleStatus {
    pub fn state(&self) -> u8 {
        self.machine.lock().unwrap_or_else(|e| e.into_inner()).current()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_node_walk_of_a_lifecycle_manager() {
        let mut m = Machine::default();
        assert_eq!(m.current(), state::UNCONFIGURED);
        assert_eq!(m.available().iter().map(|t| t.transition.id).collect::<Vec<_>>(), vec![1, 5]);
        // configure by id, activate by label, deactivate, activate, shutdown by label from active (id 7).
        let e = m.begin(transition::CONFIGURE, "").unwrap();
        assert_eq!((e.start_state.id, e.goal_state.id), (state::UNCONFIGURED, state::CONFIGURING));
        assert!(m.available().is_empty(), "nothing may be requested while configuring");
        assert_eq!(m.begin(transition::CONFIGURE, ""), Err(Refused::Busy("configuring")));
        let e = m.finish(Outcome::Success);
        assert_eq!((e.transition.id, e.transition.label.as_str(), e.goal_state.label.as_str()), (10, "transition_success", "inactive"));
        m.begin(0, "activate").unwrap();
        assert_eq!(m.finish(Outcome::Success).goal_state.id, state::ACTIVE);
        assert_eq!(m.available().iter().map(|t| t.transition.label.as_str()).collect::<Vec<_>>(), vec!["deactivate", "shutdown"]);
        m.begin(transition::DEACTIVATE, "").unwrap();
        assert_eq!(m.finish(Outcome::Success).goal_state.id, state::INACTIVE);
        m.begin(transition::ACTIVATE, "").unwrap();
        m.finish(Outcome::Success);
        assert_eq!(m.shutdown_id(), Some(transition::ACTIVE_SHUTDOWN));
        let e = m.begin(0, "shutdown").unwrap();
        assert_eq!((e.transition.id, e.goal_state.id), (transition::ACTIVE_SHUTDOWN, state::SHUTTINGDOWN));
        assert_eq!(m.finish(Outcome::Success).goal_state.id, state::FINALIZED);
        assert!(m.available().is_empty() && m.shutdown_id().is_none());
        assert_eq!(m.begin(0, "configure"), Err(Refused::NotAvailable("configure".into(), "finalized")));
    }

    #[test]
    fn failures_and_errors_go_where_rcl_sends_them() {
        let mut m = Machine::default();
        // A failed configure (a bad weights file): back to unconfigured.
        m.begin(transition::CONFIGURE, "").unwrap();
        let e = m.finish(Outcome::Failure);
        assert_eq!((e.transition.id, e.goal_state.id), (11, state::UNCONFIGURED));
        // Not from here: activate needs inactive; an unknown id or label is refused and changes nothing.
        assert_eq!(m.begin(transition::ACTIVATE, ""), Err(Refused::NotAvailable("3".into(), "unconfigured")));
        assert!(m.begin(0, "fly").is_err() && m.begin(99, "").is_err());
        assert_eq!(m.current(), state::UNCONFIGURED);
        // An error goes to errorprocessing, whose success is unconfigured.
        m.begin(transition::CONFIGURE, "").unwrap();
        assert_eq!(m.finish(Outcome::Error).goal_state.id, state::ERRORPROCESSING);
        assert_eq!(m.finish(Outcome::Success).goal_state.id, state::UNCONFIGURED);
        // A label wins over the id, as in rclcpp.
        assert_eq!(m.begin(transition::CLEANUP, "configure").unwrap().transition.id, transition::CONFIGURE);
    }

    #[test]
    fn the_graph_has_every_state_three_outcomes() {
        let g = transition_graph();
        assert_eq!(g.len(), 25);
        for s in [state::CONFIGURING, state::CLEANINGUP, state::SHUTTINGDOWN, state::ACTIVATING, state::DEACTIVATING, state::ERRORPROCESSING] {
            assert_eq!(g.iter().filter(|t| t.start_state.id == s).count(), 3, "{}", state_label(s));
        }
        assert_eq!(available_states().len(), 11);
    }
}
