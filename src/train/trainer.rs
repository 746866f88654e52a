//! The training loop: data, model and optimiser set-up, epochs with progress bars, per-epoch validation,
//! checkpoints (each committed whole) and exact resume.
use super::augment::{color_augment, noisy_speed};
use super::balance::LossBalance;
use super::cache::{Cache, Preprocessor};
use super::adamw;
use super::checkpoint;
use super::config::{RunState, TrainConfig};
use super::ema::Ema;
use super::loss::{batch, loss, visible_mask};
use super::sampling::{epoch_order, pull_away_frames, red_light_frames, turn_frames, left_turn_frames, vehicle_stop_frames, without_frames};
use super::validate::{split_routes, validate, Validation};
use crate::planning::PlanningConfig;
use crate::model::{Config, Model};
use anyhow::{bail, Context, Result};
use rand::{seq::SliceRandom, Rng, SeedableRng};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{nn, Device, Tensor};

/// The trainer's AdamW: ours, whose moments are saved with the checkpoint, or libtorch's (`--libtorch-adamw`).
pub enum Optimizer {
    Saved(adamw::AdamW),
    Libtorch(nn::Optimizer),
}

impl Optimizer {
    fn set_lr(&mut self, lr: f64) {
        match self {
            Self::Saved(o) => o.lr = lr,
            Self::Libtorch(o) => o.set_lr(lr),
        }
    }

    fn backward_step(&mut self, loss: &Tensor) {
        match self {
            Self::Saved(o) => o.backward_step(loss),
            Self::Libtorch(o) => o.backward_step(loss),
        }
    }
}

/// Train; returns the path of the final weights.
pub fn train(cfg: &TrainConfig, device: Device, resume: bool) -> Result<PathBuf> {
    // Checked before the caches are built (minutes), not when the epoch order is made.
    if cfg.oversample_turns + cfg.oversample_left_turns > 0 && !(0.0..=180.0).contains(&cfg.turn_min_deg) {
        bail!("turn_min_deg is {}°: a target bearing threshold must lie in 0..=180", cfg.turn_min_deg);
    }
    let t0 = Instant::now();
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let ckpt = cfg.out.join("checkpoint.safetensors");
    let state_path = cfg.out.join(checkpoint::STATE_FILE);
    if let Some(what) = checkpoint::recover(&cfg.out)? {
        log::warn!("{}: {what}", cfg.out.display());
    }
    let (model, mut state) = init_model(cfg, device, resume, &ckpt, &state_path)?;
    // The EMA copy; made before the training seed is set, so that the raw run is the same with and without it.
    let ema_ckpt = cfg.out.join("checkpoint_ema.safetensors");
    let ema = init_ema(cfg, device, resume, &model, &ema_ckpt)?;
    std::fs::write(cfg.out.join("train_config.yaml"), serde_yaml::to_string(cfg)?)?;
    // Data: held-out validation routes, then both caches through the inference preprocessing.
    let (routes, val_routes) = split_routes(cfg)?;
    let hw = model.net.config().backbone.image_size;
    let train_set = Cache::build_with(&routes, hw, cfg.jobs, "train", cfg.shift_augment > 0.0)?;
    let val_set = Cache::build(&val_routes, hw, cfg.jobs, "validation")?;
    let max_hits = Preprocessor::new(hw).max_hits() as f64;
    // The BEV semantic loss needs the head and the labels; asking for it without either is an error, not a no-op.
    let bev_flag = match (cfg.bev_semantic_weight > 0.0, cfg.bev_semantic_balance > 0.0) {
        (true, true) => bail!("--bev-semantic-weight and --bev-semantic-balance both given: pass one"),
        (true, false) => Some(format!("--bev-semantic-weight {}", cfg.bev_semantic_weight)),
        (false, true) => Some(format!("--bev-semantic-balance {}", cfg.bev_semantic_balance)),
        (false, false) => None,
    };
    let visible = bev_flag.is_some().then(|| visible_mask(device));
    if let Some(flag) = &bev_flag {
        if !model.net.config().aux.bev_semantic {
            bail!("{flag} but preset `{}` has no BEV semantic head (aux.bev_semantic); leave the BEV loss off", cfg.preset);
        }
        if train_set.bev_labels.is_none() {
            bail!("{flag} but some training frames under {:?} have no bev_semantics/ label (collected before the labels existed?); recollect or leave the BEV loss off", cfg.data);
        }
    }
    let mut balance = (cfg.bev_semantic_balance > 0.0).then(|| LossBalance::new(cfg.bev_semantic_balance, state.bev_balance_ema));
    log::info!("{} training frames from {} routes, {} validation frames from {} routes", train_set.len(), routes.len(), val_set.len(), val_routes.len());

    let opt_path = cfg.out.join("optimizer.safetensors");
    let mut opt = optimizer(cfg, &model, state.step, &opt_path)?;
    // Both generators from (seed, epoch). The shipped recipe's stream (--libtorch-adamw) seeds them once here and
    // draws on across epochs.
    let seed_epoch = |epoch: usize| {
        tch::manual_seed(cfg.seed as i64 + epoch as i64);
        rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(epoch as u64))
    };
    let mut rng = seed_epoch(state.epoch);
    // The log continues the checkpoint's (rows logged after it are logged again), or starts afresh.
    let metrics_path = cfg.out.join("metrics.jsonl");
    if state.step > 0 {
        let dropped = checkpoint::trim_log(&metrics_path, state.step)?;
        if dropped > 0 {
            log::info!("{}: dropped {dropped} rows logged after the checkpoint", metrics_path.display());
        }
    } else if metrics_path.exists() {
        std::fs::remove_file(&metrics_path).with_context(|| format!("removing {}", metrics_path.display()))?;
    }
    let mut metrics = std::fs::OpenOptions::new().create(true).append(true).open(&metrics_path)?;
    let epoch_frames = epoch_frames(cfg, &train_set)?;
    let steps_per_epoch = epoch_frames.len().div_ceil(cfg.batch_size as usize);
    let wall0 = state.wall_s;
    let steps_spent = |step: u64| cfg.max_steps.is_some_and(|m| step >= m);
    while state.epoch < cfg.epochs {
        // Both generators restart from (seed, epoch) every epoch, so that a resumed run (weights, AdamW's moments
        // and this) continues bit for bit the run that stopped.
        if !cfg.libtorch_adamw {
            rng = seed_epoch(state.epoch);
        }
        let lr = cfg.lr_at_epoch(state.epoch);
        if lr != cfg.lr {
            log::info!("epoch {}: learning rate {lr:.1e}", state.epoch + 1);
        }
        opt.set_lr(lr);
        let mut order = epoch_frames.clone();
        order.shuffle(&mut rng);
        let bar = indicatif::ProgressBar::new(steps_per_epoch as u64);
        bar.set_style(indicatif::ProgressStyle::with_template(&format!("epoch {}/{} {{bar:40}} {{pos}}/{{len}} {{elapsed_precise}} eta {{eta}} {{msg}}", state.epoch + 1, cfg.epochs)).unwrap());
        let (mut sum, mut bev_sum, mut count) = (0.0, 0.0, 0usize);
        for idx in order.chunks(cfg.batch_size as usize) {
            // Swap frames for their camera-shift twins (stored `frames` rows further on) with chance `shift_augment`.
            let idx: Vec<i64> = idx.iter().map(|&i| if train_set.has_shifted && rng.gen_bool(cfg.shift_augment.min(1.0)) { i + train_set.frames } else { i }).collect();
            let mut b = batch(&train_set, &idx, device, max_hits, visible.as_ref());
            b.image = color_augment(&b.image, cfg.color_jitter);
            b.speed = noisy_speed(&b.speed, cfg.speed_noise);
            let parts = loss(&model, &b, cfg.noises_per_frame, cfg.metric_loss);
            // `loss` stays the x0 loss (comparable with runs without the auxiliary head); the BEV loss is logged apart.
            let lv = f64::try_from(&parts.x0)?;
            let bv = parts.bev.as_ref().map(f64::try_from).transpose()?;
            let bev_weight = match (&mut balance, bv) {
                (Some(bal), Some(bv)) => bal.weight(lv, bv),
                _ => cfg.bev_semantic_weight,
            };
            state.bev_balance_ema = balance.as_ref().and_then(|b| b.ema);
            let l = parts.total(bev_weight);
            opt.backward_step(&l);
            if let Some((_, e)) = &ema {
                e.update();
            }
            let total = f64::try_from(&l)?;
            if !total.is_finite() {
                bail!("loss became {total} at step {}", state.step);
            }
            sum += lv;
            bev_sum += bv.unwrap_or(0.0);
            count += 1;
            state.step += 1;
            bar.inc(1);
            if count % 10 == 0 {
                bar.set_message(format!("loss {:.4}", sum / count as f64));
                let mut row = serde_json::json!({"kind": "train", "epoch": state.epoch, "step": state.step, "loss": sum / count as f64, "wall_s": wall0 + t0.elapsed().as_secs_f64()});
                if parts.bev.is_some() {
                    row["bev_loss"] = serde_json::json!(bev_sum / count as f64);
                    row["bev_weight"] = serde_json::json!(bev_weight);
                }
                writeln!(metrics, "{row}")?;
            }
            if steps_spent(state.step) {
                break;
            }
        }
        bar.finish();
        if steps_spent(state.step) {
            log::warn!("stopping at step {} (--max-steps)", state.step);
            break;
        }
        state.epoch += 1;
        // The EMA first: `validate` reseeds, so the raw validation leaves the RNG as a run without EMA does.
        let v_ema = ema.as_ref().map(|(m, _)| validate(m, &val_set, cfg, max_hits)).transpose()?;
        let v = validate(&model, &val_set, cfg, max_hits)?;
        state.wall_s = wall0 + t0.elapsed().as_secs_f64();
        let log_val = |what: &str, v: &Validation| {
            let bev = v.bev_loss.zip(v.bev_miou).map(|(l, m)| format!(", BEV CE {l:.3}, BEV mIoU {m:.3}")).unwrap_or_default();
            log::info!("epoch {}{what}: train loss {:.4}, val loss {:.4}, minADE {:.3} m, minFDE {:.3} m, selected ADE {:.3} m, σ²_s mean {:.3}{bev}", state.epoch, sum / count.max(1) as f64, v.loss, v.min_ade, v.min_fde, v.selected_ade, v.sigma2_s_mean)
        };
        log_val(if v_ema.is_some() { " (raw weights)" } else { "" }, &v);
        // `val` is what final.safetensors will hold: the EMA when there is one, with the raw weights as `val_raw`.
        let mut row = serde_json::json!({"kind": "val", "epoch": state.epoch, "step": state.step, "train_loss": sum / count.max(1) as f64, "val": v_ema.as_ref().unwrap_or(&v), "wall_s": state.wall_s});
        if visible.is_some() {
            row["train_bev_loss"] = serde_json::json!(bev_sum / count.max(1) as f64);
        }
        if let Some(ve) = &v_ema {
            log_val(" (EMA weights)", ve);
            row["val_raw"] = serde_json::json!(v);
        }
        writeln!(metrics, "{row}")?;
        checkpoint::commit(&cfg.out, &state, |dir| {
            let staged = |p: &Path| dir.join(p.file_name().expect("checkpoint paths name files"));
            model.save(&staged(&ckpt))?;
            if let Optimizer::Saved(o) = &opt {
                o.save(&staged(&opt_path))?;
            }
            if let Some((m, _)) = &ema {
                m.save(&staged(&ema_ckpt))?;
            }
            Ok(())
        })?;
        if cfg.max_minutes.is_some_and(|m| t0.elapsed().as_secs_f64() > m * 60.0) {
            log::warn!("stopping after epoch {} at the {} min budget (resume with --resume)", state.epoch, cfg.max_minutes.unwrap());
            break;
        }
    }
    let last = cfg.out.join("final.safetensors");
    match &ema {
        Some((m, _)) => {
            m.save(&last)?;
            model.save(&cfg.out.join("final_raw.safetensors"))?;
        }
        None => model.save(&last)?,
    }
    Ok(last)
}

/// The model to train: the checkpoint's when resuming, else a seeded init of the preset (with a TF++ backbone if
/// asked for), with the run state that goes with it.
fn init_model(cfg: &TrainConfig, device: Device, resume: bool, ckpt: &Path, state_path: &Path) -> Result<(Model, RunState)> {
    if resume && ckpt.exists() {
        let st: RunState = serde_json::from_str(&std::fs::read_to_string(state_path).with_context(|| format!("reading {}", state_path.display()))?)?;
        log::info!("resuming from {} (epoch {}, step {})", ckpt.display(), st.epoch, st.step);
        return Ok((Model::load(ckpt, device)?, st));
    }
    let mut mc = Config::preset(&cfg.preset).with_context(|| format!("unknown preset `{}` (have {:?})", cfg.preset, Config::PRESETS))?;
    mc.denoiser.use_discrete_command |= cfg.discrete_command;
    let mut m = Model::new_init(&mc, device, cfg.seed as i64)?;
    if let Some(b) = &cfg.init_backbone {
        m.load_backbone(b)?;
    }
    Ok((m, RunState::default()))
}

/// The EMA shadow model and its updater, when `ema_decay` asks for one.
fn init_ema(cfg: &TrainConfig, device: Device, resume: bool, model: &Model, ema_ckpt: &Path) -> Result<Option<(Model, Ema)>> {
    if cfg.ema_decay <= 0.0 {
        return Ok(None);
    }
    let resumed = resume && ema_ckpt.exists();
    let shadow = if resumed { Model::load(ema_ckpt, device)? } else { Model::new_init(model.net.config(), device, cfg.seed as i64)? };
    let e = Ema::new(&shadow.vs, &model.vs, cfg.ema_decay, resumed)?;
    Ok(Some((shadow, e)))
}

/// AdamW: ours, whose moments are saved and restored, or libtorch's for the shipped recipe.
fn optimizer(cfg: &TrainConfig, model: &Model, step: u64, opt_path: &Path) -> Result<Optimizer> {
    if cfg.libtorch_adamw {
        if step > 0 {
            log::warn!("--libtorch-adamw: AdamW's moments start from zero on resume");
        }
        return Ok(Optimizer::Libtorch(adamw::libtorch(&model.vs, cfg.lr, cfg.weight_decay)?));
    }
    let mut o = adamw::AdamW::new(&model.vs, cfg.lr, cfg.weight_decay);
    if step > 0 {
        if opt_path.exists() {
            o.load(opt_path)?;
        } else {
            log::warn!("{} is missing (a checkpoint written without it): AdamW's moments start from zero", opt_path.display());
        }
    }
    Ok(Optimizer::Saved(o))
}

/// One epoch's frames before shuffling: every training frame, the oversampled ones again, less the dropped ones.
fn epoch_frames(cfg: &TrainConfig, train_set: &Cache) -> Result<Vec<i64>> {
    // Each oversampled list is found only when its copies are asked for.
    let oversampled = |copies: usize, what: &str, find: &dyn Fn() -> Result<Vec<i64>>| -> Result<Vec<i64>> {
        if copies == 0 {
            return Ok(vec![]);
        }
        let frames = find()?;
        log::info!("{} {what}, each {copies} more times per epoch", frames.len());
        Ok(frames)
    };
    let (plain, brake_speed) = (|t: &Tensor| t.narrow(0, 0, train_set.frames), PlanningConfig::default().controller.brake_speed);
    let pull_aways = oversampled(cfg.oversample_pull_away, "pull-away frames", &|| pull_away_frames(&plain(&train_set.speeds), &plain(&train_set.waypoints), brake_speed))?;
    let turns = oversampled(cfg.oversample_turns, &format!("turning frames (target {}° or more off)", cfg.turn_min_deg), &|| turn_frames(&plain(&train_set.target_points), cfg.turn_min_deg))?;
    let left_turns = oversampled(cfg.oversample_left_turns, &format!("left-turning frames (target {}° or more to the left)", cfg.turn_min_deg), &|| left_turn_frames(&plain(&train_set.target_points), cfg.turn_min_deg))?;
    let vehicle_stops = oversampled(cfg.oversample_vehicle_stops, "frames where the expert stops for a vehicle", &|| vehicle_stop_frames(&train_set.situations, &plain(&train_set.waypoints), brake_speed))?;
    let mut frames = epoch_order(train_set.len(), &[(&pull_aways, cfg.oversample_pull_away), (&turns, cfg.oversample_turns), (&left_turns, cfg.oversample_left_turns), (&vehicle_stops, cfg.oversample_vehicle_stops)]);
    if cfg.drop_red_light_frames {
        let dropped = red_light_frames(&train_set.situations);
        log::info!("leaving out {} red-light frames (a red light within 10 m) of {}", dropped.len(), train_set.len());
        frames = without_frames(frames, &dropped, train_set.len());
    }
    Ok(frames)
}
