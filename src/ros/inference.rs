//! The inference stage: the model built from the parameters, and the thread that owns it, takes paired frames from
//! the slot, runs the pipeline and hands the plan to the control, then the rest to the side outputs.
use super::params::Dynamic;
use super::control::*;
use super::outputs::*;
use super::msgs::*;
use super::params::NodeParams;
use super::safety::{Command, Planned};
use super::state::{lock, Shared};
use crate::model::{LoadOptions, WeightsSource};
use crate::pipeline::{Pipeline, SamplingConfig, SensorFrame};
use crate::planning::PlanningConfig;
use crate::preprocess::lidar::Extrinsics;
use crate::preprocess::{ImageView, LidarConfig};
use anyhow::{Context as _, Result};
use std::sync::{Arc, Mutex};
use std::time::Duration;


/// TEST ONLY faults for the inference thread, from `~/test_only/inject_fault` when `test_only.fault_injection`:
/// `stall S` sleeps S seconds inside the next frame, `error N` fails the next N frames, `panic N` panics inside
/// the next N frames.
#[derive(Debug, Default)]
pub(super) struct Injected {
    pub(super) stall_s: f64,
    pub(super) errors: u32,
    pub(super) panics: u32,
}

impl Injected {
    pub(super) fn parse(cmd: &str) -> Option<Injected> {
        let (what, n) = cmd.trim().split_once(' ')?;
        let n: f64 = n.trim().parse().ok().filter(|x: &f64| x.is_finite() && *x >= 0.0 && *x <= 600.0)?;
        match what {
            "stall" => Some(Injected { stall_s: n, ..Default::default() }),
            "error" => Some(Injected { errors: n as u32, ..Default::default() }),
            "panic" => Some(Injected { panics: n as u32, ..Default::default() }),
            _ => None,
        }
    }
}

/// The model and the per-frame pipeline as the parameters ask for them.
pub(super) fn build_pipeline(params: &NodeParams) -> Result<Pipeline> {
    let device = crate::model::parse_device(&params.device).context("parameter `device`")?;
    let source = if params.init_random_preset.is_empty() {
        WeightsSource::File(params.weights.clone().into())
    } else {
        WeightsSource::InitRandom { preset: params.init_random_preset.clone(), seed: params.seed }
    };
    let (model, origin) = LoadOptions { source, device, force_bf16_on_cpu: false, parallel_on_cpu: Some(params.parallel_on_cpu) }.load().context("parameter `weights` (or `init_random_preset` for untrained weights)")?;
    if !params.init_random_preset.is_empty() {
        log::warn!("running {origin}: not a driving policy");
    }
    let e = &params.lidar_extrinsics;
    let lidar = LidarConfig { extrinsics: Extrinsics { translation: [e[0], e[1], e[2]], rpy: [e[3], e[4], e[5]] }, merge_previous_sweep: params.lidar_merge_previous_sweep, ..Default::default() };
    let dynamic = Dynamic::from_params(params);
    let sampling = SamplingConfig { num_candidates: dynamic.num_candidates, ddim_steps: dynamic.ddim_steps, eta: dynamic.eta, seed: Some(params.seed) };
    let planning = PlanningConfig { lambda: dynamic.safety_rule.then_some(dynamic.safety_lambda), selection: dynamic.selection, seed: params.seed as u64, creep: crate::planning::CreepConfig { reset_m: params.creep_reset_m, pinned_s: params.creep_pinned_s, back_off_s: params.creep_back_off_s, ..crate::planning::CreepConfig::after(params.creep_after_s) }, ..Default::default() };
    let mut pipe = Pipeline::new(model, sampling, lidar, planning)?;
    // A frame's noise follows its stamp, so that a recorded segment replayed into the node reproduces its candidates.
    pipe.seed_noise_by_stamp(true);
    Ok(pipe)
}


/// The inference thread owns the pipeline; the receiver hears when it has ended.
pub(super) fn spawn_inference(pipeline: Pipeline, l: Loops, side: Arc<SideOutputs>, injected: Arc<Mutex<Injected>>, params: &NodeParams) -> Result<std::sync::mpsc::Receiver<()>> {
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let base = params.base_frame.clone();
    // The split over two inference threads runs on the CPU only (`EnDfuser::parallel`); on CUDA all cores stay.
    let split = params.parallel_on_cpu && pipeline.model.device == tch::Device::Cpu;
    let threads = match params.torch_threads {
        0 if split => std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1)) as i64,
        t => t,
    };
    std::thread::Builder::new().name("inference".into()).spawn(move || {
        if threads > 0 {
            tch::set_num_threads(threads as i32); // OpenMP settings are per calling thread
        }
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| inference_loop(pipeline, &l.shared, &l.control, &side, &l.dynamic, &injected, base)));
        if r.is_err() {
            log::error!("the inference thread panicked outside a frame; the control loop brakes from here on");
        }
        l.shared.set_inference_exited();
        let _ = done_tx.send(());
    })?;
    Ok(done_rx)
}

pub(super) fn inference_loop(mut pipe: Pipeline, sh: &Shared, ctl: &ControlOut, side: &SideOutputs, dy: &Mutex<Dynamic>, inj: &Mutex<Injected>, base: String) {
    let mut applied: Option<Dynamic> = None;
    let mut activation = 0;
    while let Some(pf) = sh.wait_frame() {
        if !ctl.is_active() {
            continue; // configured but inactive: inputs are kept fresh, nothing is planned
        }
        let a = ctl.activations.load(std::sync::atomic::Ordering::SeqCst);
        if a != activation {
            pipe.reset_creep();
            activation = a;
        }
        sh.set_busy(true);
        let (img, cloud) = (&pf.image, &pf.cloud);
        let d = lock(dy).clone();
        if applied.as_ref() != Some(&d) {
            let s = pipe.sampling().clone();
            if let Err(e) = pipe.set_sampling(SamplingConfig { num_candidates: d.num_candidates, ddim_steps: d.ddim_steps, eta: d.eta, ..s }) {
                log::error!("rejected sampling parameters: {e}");
            }
            pipe.planner.cfg.lambda = d.safety_rule.then_some(d.safety_lambda);
            pipe.planner.cfg.selection = d.selection;
            applied = Some(d.clone());
        }
        let stamp = img.header.stamp.max(cloud.header.stamp);
        let (target, speed, pose, command) = sh.guidance();
        let (Some(target), Some(speed), Some(command)) = (target, speed, command) else {
            let why = if command.is_none() { "no driving command yet (the model reads topics.command)" } else { "no target point or speed yet" };
            sh.frame_failed(why.into());
            ctl.on_failure(sh, &d, why.into());
            sh.set_busy(false);
            continue;
        };
        let fields = super::state::fields(cloud);
        let Ok(encoding) = img.encoding.parse() else {
            sh.set_busy(false);
            continue; // rejected at receive time already
        };
        pipe.set_lidar_to_base(sh.lidar_mount(&cloud.header.frame_id, &img.header.frame_id));
        let frame = SensorFrame {
            image: ImageView { width: img.width, height: img.height, step: img.step, encoding, data: &img.data },
            cloud: super::state::cloud_view(cloud, &fields),
            pose,
            target,
            speed,
            command,
            stamp_s: Some(stamp.as_secs_f64()),
        };
        let fault = std::mem::take(&mut *lock(inj));
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if fault.stall_s > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(fault.stall_s));
            }
            if fault.panics > 0 {
                panic!("TEST ONLY: injected panic");
            }
            if fault.errors > 0 {
                return Err("TEST ONLY: injected inference error".to_string());
            }
            pipe.run(&frame).map_err(|e| e.to_string())
        }));
        // Leftover injected errors and panics apply to the following frames.
        if fault.errors > 1 || fault.panics > 1 {
            let mut i = lock(inj);
            i.errors += fault.errors.saturating_sub(1);
            i.panics += fault.panics.saturating_sub(1);
        }
        match outcome {
            Ok(Ok(r)) => {
                let p = &r.plan;
                let command = Command { throttle: p.control.throttle as f32, steer: p.control.steer as f32, brake: p.control.brake as f32, reverse: p.control.reverse, linear_x: p.twist.linear_x, angular_z: p.twist.angular_z };
                // Control first; everything else after, from its own thread.
                ctl.on_plan(sh, &d, Planned { command, sensor_at: pf.ready_at }, stamp);
                let ms = r.times.total_ms();
                let (speed_var, brake) = (p.uncertainty.speed_var, p.safety_brake);
                if let Some(t) = &ctl.taps {
                    t.rec.plan(t.now_ns(), speed_var, brake);
                }
                let header = Header { stamp, frame_id: base.clone() };
                let out = FrameOut { result: r, header, lambda: pipe.planner.cfg.lambda, lateral_arc_length: pipe.planner.cfg.lateral_arc_length, ddim_steps: pipe.sampling().ddim_steps };
                if ctl.is_active() && side.offer(out) {
                    lock(&sh.stats).output_drops += 1;
                }
                let total = (sh.now() - pf.ready_at) * 1e3;
                let wait = (pf.taken_at - pf.ready_at) * 1e3;
                sh.frame_done(ms, speed_var, brake, (total, wait, ms));
            }
            Ok(Err(e)) => {
                sh.frame_failed(e.clone());
                ctl.on_failure(sh, &d, e);
            }
            Err(panic) => {
                let msg = panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "unknown panic".into());
                lock(&sh.stats).panics += 1;
                sh.frame_failed(format!("panic in inference: {msg}"));
                ctl.on_failure(sh, &d, format!("panic in inference: {msg}"));
            }
        }
        sh.set_busy(false);
    }
}
