//! The managed node: rcl_lifecycle's machine ([`super::lifecycle`]) over the node's stages, and its services.
use super::lifecycle::LifecycleStatus;
use super::params::Dynamic;
use super::clock::*;
use super::control::*;
use super::inference::*;
use super::outputs::*;
use super::qos::*;
use super::param_server::ParamServer;
use super::lifecycle;
use super::state::{lock, Shared};
use crate::pipeline::Pipeline;
use anyhow::Result;
use ros2_client::dds::{Context, Publisher};
use std::sync::{Arc, Mutex};
use std::time::Duration;


/// The managed node: rcl_lifecycle's machine over the node's stages. Configure builds the model (or takes the one
/// built at start-up), warms it up and starts the inference thread; activate lets plans reach the control;
/// deactivate brakes for [`SHUTDOWN_GRACE`] and then leaves the control silent; cleanup ends the inference thread,
/// which frees the model; shutdown, from any state, brakes first and then cleans up. One transition at a time.
pub(super) struct Managed {
    pub(super) busy: Mutex<()>,
    pub(super) status: Arc<LifecycleStatus>,
    pub(super) events: Publisher<lifecycle::TransitionEvent>,
    pub(super) clock: Arc<NodeClock>,
    pub(super) ps: Arc<ParamServer>,
    pub(super) shared: Arc<Shared>,
    pub(super) control: Arc<ControlOut>,
    pub(super) side: Arc<SideOutputs>,
    pub(super) dynamic: Arc<Mutex<Dynamic>>,
    pub(super) injected: Arc<Mutex<Injected>>,
    /// The running inference thread's end signal, between a configure and a cleanup.
    pub(super) inference: Mutex<Option<std::sync::mpsc::Receiver<()>>>,
    /// Whether `~/command` was subscribed at start-up (a model that reads it needs it).
    pub(super) command_subscribed: bool,
    /// The model built before the ROS side under `autostart`, for the first configure.
    pub(super) prebuilt: Mutex<Option<Pipeline>>,
}

impl Managed {
    pub(super) fn state(&self) -> u8 {
        lock(&self.status.machine).current()
    }

    pub(super) fn publish_event(&self, t: &lifecycle::TransitionDescription) {
        let e = lifecycle::TransitionEvent { timestamp: self.clock.nanos().max(0) as u64, transition: t.transition.clone(), start_state: t.start_state.clone(), goal_state: t.goal_state.clone() };
        if let Err(e) = self.events.publish(e) {
            log::debug!("transition_event publish: {e:?}");
        }
    }

    /// Run one requested transition (by label when it has one, else by id) to its end; whether it succeeded.
    pub(super) fn change(&self, id: u8, label: &str) -> bool {
        let _one = lock(&self.busy);
        let begun = lock(&self.status.machine).begin(id, label);
        let first = match begun {
            Ok(t) => t,
            Err(e) => {
                log::warn!("lifecycle: {e}");
                return false;
            }
        };
        self.publish_event(&first);
        log::info!("lifecycle: {} ({} → {})", first.transition.label, first.start_state.label, first.goal_state.label);
        use lifecycle::transition as t;
        let result = match first.transition.id {
            t::CONFIGURE => self.on_configure(),
            t::CLEANUP => self.on_cleanup(Duration::from_secs(10)),
            t::ACTIVATE => {
                self.control.activate();
                Ok(())
            }
            t::DEACTIVATE => {
                self.control.deactivate(SHUTDOWN_GRACE);
                Ok(())
            }
            _ => self.on_shutdown(),
        };
        let outcome = match &result {
            Ok(()) => lifecycle::Outcome::Success,
            Err(_) => lifecycle::Outcome::Failure,
        };
        *lock(&self.status.failure) = result.as_ref().err().map(|why| format!("{}: {why}", first.transition.label));
        if let Err(why) = &result {
            log::error!("lifecycle: {} failed: {why}", first.transition.label);
        }
        let second = lock(&self.status.machine).finish(outcome);
        self.ps.reload_allowed.store(second.goal_state.id != lifecycle::state::ACTIVE, std::sync::atomic::Ordering::SeqCst);
        self.publish_event(&second);
        log::info!("lifecycle: now {}", second.goal_state.label);
        result.is_ok()
    }

    /// The model from the current parameters (or the start-up one), checked by one warm-up inference, then the
    /// inference thread. A failure leaves nothing running.
    pub(super) fn on_configure(&self) -> std::result::Result<(), String> {
        let params = self.ps.current();
        let mut pipeline = match lock(&self.prebuilt).take() {
            Some(p) => p,
            None => build_pipeline(&params).map_err(|e| format!("{e:#}"))?,
        };
        let uses_command = pipeline.model.net.uses_command();
        if uses_command && !self.command_subscribed {
            return Err(format!("the model reads the driving command, but the node started with a model that does not and so has no `{}` subscription: restart it", params.topic_command));
        }
        pipeline.warm_up().map_err(|e| format!("warm-up inference: {e}"))?;
        self.shared.set_requiring_command(uses_command);
        self.shared.start_inference();
        let loops = Loops { shared: self.shared.clone(), control: self.control.clone(), dynamic: self.dynamic.clone() };
        let done = spawn_inference(pipeline, loops, self.side.clone(), self.injected.clone(), &params).map_err(|e| format!("inference thread: {e}"))?;
        *lock(&self.inference) = Some(done);
        Ok(())
    }

    /// End the inference thread (it frees the model), waiting up to `wait` for a frame in flight.
    pub(super) fn on_cleanup(&self, wait: Duration) -> std::result::Result<(), String> {
        self.shared.shutdown();
        match lock(&self.inference).take() {
            Some(done) => done.recv_timeout(wait).map_err(|_| format!("the inference thread did not end within {:.1} s", wait.as_secs_f64())),
            None => Ok(()),
        }
    }

    /// Brake first, whatever the state, then clean up.
    pub(super) fn on_shutdown(&self) -> std::result::Result<(), String> {
        self.control.deactivate(SHUTDOWN_GRACE);
        self.on_cleanup(SHUTDOWN_GRACE)
    }

    /// SIGINT / SIGTERM: the shutdown transition from the current state (none once finalized).
    pub(super) fn shutdown_now(&self) -> bool {
        let id = lock(&self.status.machine).shutdown_id();
        match id {
            Some(id) => self.change(id, ""),
            None => {
                self.control.deactivate(SHUTDOWN_GRACE);
                true
            }
        }
    }
}

/// lifecycle_msgs' five services, in each request's own format (ros::services). A change of state runs off the
/// DDS tasks (a configure loads a model) and is answered when it has ended, as rclcpp answers.
pub(super) fn serve_lifecycle(ctx: &Context, fq: &str, m: &Arc<Managed>) -> Result<()> {
    use lifecycle::*;
    fn serve_one<Req, Resp>(ctx: &Context, fq: &str, name: &str, ty: &str, m: Arc<Managed>, f: fn(&Managed, Req) -> Resp) -> Result<()>
    where
        Req: serde::de::DeserializeOwned + Send + 'static,
        Resp: serde::Serialize + Send + Sync + 'static,
    {
        let qos: ros2_client::dds::rustdds::QosPolicies = (&reliable(10)).into();
        let sh = m.shared.clone();
        let undecodable = move |why: &str| sh.undecodable("lifecycle_services", why);
        super::services::spawn_server(&ctx.domain_participant(), (fq, name, "lifecycle_msgs", ty), &qos, super::services::Handler::Blocking, undecodable, move |r| f(&m, r))?;
        Ok(())
    }
    serve_one::<ChangeStateRequest, ChangeStateResponse>(ctx, fq, "change_state", "ChangeState", m.clone(), |m, r| ChangeStateResponse { success: m.change(r.transition.id, &r.transition.label) })?;
    serve_one::<EmptyRequest, GetStateResponse>(ctx, fq, "get_state", "GetState", m.clone(), |m, _| GetStateResponse { current_state: LcState::of(m.state()) })?;
    serve_one::<EmptyRequest, GetAvailableStatesResponse>(ctx, fq, "get_available_states", "GetAvailableStates", m.clone(), |_, _| GetAvailableStatesResponse { available_states: available_states() })?;
    serve_one::<EmptyRequest, GetAvailableTransitionsResponse>(ctx, fq, "get_available_transitions", "GetAvailableTransitions", m.clone(), |m, _| GetAvailableTransitionsResponse { available_transitions: lock(&m.status.machine).available() })?;
    serve_one::<EmptyRequest, GetAvailableTransitionsResponse>(ctx, fq, "get_transition_graph", "GetAvailableTransitions", m.clone(), |_, _| GetAvailableTransitionsResponse { available_transitions: transition_graph() })?;
    Ok(())
}
