//! The training configuration: a TOML file whose every field has the paper's default and can be
//! overridden on the command line as `--set section.field=value`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::learner::{AdaptationConfig, LookaheadFit, LossWeights};
use crate::network::ModelConfig;
use metaview_core::selection::MovePolicy;
use metaview_runtime::data::episode::TaskShape;

/// Largest configuration file (`--config`, a run folder's `config.toml`), in bytes.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// Most meta-training tasks a run may be configured with (`optim.tasks`, `--tasks`): far above
/// any run's (the longest are 10^5), far below TOML's integer limit of 2^63 - 1.
pub const MAX_TASKS: u64 = 1_000_000_000;
/// Most glimpses per object (`model.glimpses`, `eval --glimpses`).
pub const MAX_GLIMPSES: usize = 16;
/// Largest size of the move embedding and of the fused GRU input (`model.move_embedding`,
/// `model.fusion`), as of the GRU state (`model.hidden`).
pub const MAX_LAYER_SIZE: usize = 4096;
/// Most tasks of one evaluation (`optim.validation_tasks`, `eval --tasks`, `eval --choice-tasks`).
pub const MAX_EVAL_TASKS: u64 = 1_000_000;
/// Most validations of a run (`optim.tasks / optim.validate_every`, rounded up): every
/// validation's `metrics.csv` row is also kept in the checkpoint's header, which safetensors
/// caps at 100 MB (10^5 rows take about 15 MB).
pub const MAX_VALIDATIONS: u64 = 100_000;
/// Most tasks of one outer step (`optim.tasks_per_batch`): each holds its graph in memory.
pub const MAX_TASKS_PER_BATCH: u64 = 1024;
/// Largest seed (`optim.seed`, `data.split_seed`): TOML integers are signed 64-bit.
pub const MAX_SEED: u64 = i64::MAX as u64;

/// Where tasks come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// The view-grid dataset file.
    pub dataset: PathBuf,
    /// Class split JSON (meta_train / meta_val / meta_test); empty: a seeded split of the
    /// dataset's classes, 60% / 15% / 25% (at least one class each), written into the run folder.
    pub split: PathBuf,
    /// Seed of the split when `split` is empty, and of the instance split.
    pub split_seed: u64,
    /// The class whose instances are the labels of intra-instance tasks.
    pub intra_class: String,
    /// Intra-instance tasks: the fraction of the class's instances held out for meta-testing,
    /// then the fraction of the rest held out for meta-validation (rounded, at least one each).
    pub instance_fractions: [f64; 2],
    pub task: TaskShape,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            dataset: PathBuf::new(),
            split: PathBuf::new(),
            split_seed: 0,
            intra_class: String::new(),
            instance_fractions: [0.25, 0.2],
            task: TaskShape::default(),
        }
    }
}

/// What the network is trained for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// Meta-learning (MetaView and the view-selection baselines): the loss of each task's queries
    /// after adapting the head on its support.
    Meta,
    /// The many-shot active recognizer (LookAhead-style baseline): every object of a training
    /// task is classified among all meta-training labels by one learned linear layer
    /// (`classifier.*`), with the same REINFORCE and entropy terms. At test time that layer is
    /// replaced by a fresh one fine-tuned on the support set (`adaptation.fine_tune_*`).
    ManyShot,
    /// The policy head alone, fitted to the look-ahead teacher (`loss.lookahead*`) on a trained
    /// network (`optim.init_from`) whose every other weight and BatchNorm statistic stays fixed:
    /// deployment-mode rollouts with moves by `optim.policy`, the look-ahead term as the whole
    /// loss. The recognizer, and so the teacher's scores, do not change while the head learns.
    PolicyHead,
    /// Multi-view contrastive pretraining: every object of a training task walked twice, from two
    /// start poses, by `optim.policy` moves, the [`crate::learner::multi_view_contrastive`] term
    /// of the two final states the whole loss (`loss.contrastive_temperature`). The other walks'
    /// objects are the negatives, so no label is used. Episodic training then starts from the run
    /// (`optim.init_from`).
    Contrastive,
}

/// The optimisation schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Meta-training tasks in all.
    pub tasks: u64,
    /// Tasks per outer step (paper: 2).
    pub tasks_per_batch: u64,
    /// Outer (Adam) learning rate beta (paper: 1e-3).
    pub learning_rate: f64,
    /// Decoupled weight decay of the outer step (AdamW) on the layers' weights (not in the paper:
    /// 0). Each step shrinks them by `learning_rate * weight_decay` of their value.
    pub weight_decay: f64,
    /// Seed of the weights, the task stream and the sampled moves.
    pub seed: u64,
    /// `meta` (MetaView and the view-selection baselines) or `many-shot` (the fine-tuned
    /// many-shot baseline).
    pub objective: Objective,
    /// Move policy while training: `sample` (MetaView), `random` or `largest` (baselines).
    #[serde(with = "policy_name")]
    pub policy: MovePolicy,
    /// Never move to a view already seen while an unseen one is reachable.
    pub no_revisit: bool,
    /// Start from the best weights of this run folder instead of the seeded initialisation (for
    /// example a many-shot run: its extra classifier is ignored); empty: none.
    pub init_from: PathBuf,
    /// The many-shot run (its best weights and classifier) whose logits a many-shot student
    /// fits with `loss.distill`; empty: none.
    #[serde(skip_serializing_if = "path_is_empty")]
    pub teacher: PathBuf,
    /// Validate (and checkpoint) every this many tasks.
    pub validate_every: u64,
    /// Meta-validation tasks per validation.
    pub validation_tasks: u64,
    /// Average the weights over about this many tasks (0: off): validation reads, and
    /// `best.safetensors` keeps, an exponential moving average of every variable (Polyak
    /// averaging), while training goes on from the live weights. It damps the swings of several
    /// points between checkpoints that a constant learning rate leaves.
    #[serde(skip_serializing_if = "is_zero")]
    pub average_tasks: u64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            tasks: 20_000,
            tasks_per_batch: 2,
            learning_rate: 1e-3,
            weight_decay: 0.0,
            seed: 0,
            objective: Objective::Meta,
            init_from: PathBuf::new(),
            teacher: PathBuf::new(),
            policy: MovePolicy::Sample,
            no_revisit: true,
            validate_every: 1_000,
            validation_tasks: 200,
            average_tasks: 0,
        }
    }
}

// A configuration without a teacher keeps its bytes (and so its hashes).
fn path_is_empty(path: &PathBuf) -> bool {
    path.as_os_str().is_empty()
}

// A configuration without weight averaging keeps its bytes too.
fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// `optim.policy` in the TOML: the core's [`MovePolicy`] by its name, one of `sample`, `greedy`,
/// `random` and `largest` (the policies a run can be configured with).
mod policy_name {
    use metaview_core::selection::MovePolicy;

    const NAMES: [&str; 4] = ["sample", "greedy", "random", "largest"];

    pub fn serialize<S: serde::Serializer>(policy: &MovePolicy, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(policy.name())
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<MovePolicy, D::Error> {
        let name = <String as serde::Deserialize>::deserialize(d)?;
        match name.parse::<MovePolicy>() {
            Ok(policy) if NAMES.contains(&policy.name()) && name == policy.name() => Ok(policy),
            _ => Err(serde::de::Error::unknown_variant(&name, &NAMES)),
        }
    }
}

/// Everything a training run needs.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub data: DataConfig,
    pub model: ModelConfig,
    pub adaptation: AdaptationConfig,
    pub loss: LossWeights,
    pub optim: OptimConfig,
}

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The read error is the message, not a source: a chain printed with `{:#}` says it once.
    #[error("{}: {reason}", path.display())]
    Io { path: PathBuf, reason: metaview_runtime::limits::ReadError },
    #[error("{}: not UTF-8 text", .0.display())]
    NotText(PathBuf),
    #[error("{where_}: {message}")]
    Parse { where_: String, message: String },
    #[error("--set {0}: expected section.field=value")]
    BadOverride(String),
    #[error("field `{field}` is out of range: {message}")]
    OutOfRange { field: &'static str, message: String },
}

/// The text of the configuration file at `path`: a regular file (a FIFO is refused, not waited
/// on) of at most [`MAX_CONFIG_BYTES`].
fn read_config_text(path: &Path) -> Result<String, ConfigError> {
    let bytes = metaview_runtime::limits::read_limited(path, MAX_CONFIG_BYTES)
        .map_err(|reason| ConfigError::Io { path: path.into(), reason })?;
    String::from_utf8(bytes).map_err(|_| ConfigError::NotText(path.into()))
}

impl TrainConfig {
    /// Reads `path` (or the defaults when `None`), applies `overrides` (`a.b=value`, the value in
    /// TOML syntax or a bare string) and validates the result.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<TrainConfig, ConfigError> {
        let (text, where_) = match path {
            Some(p) => (read_config_text(p)?, p.display().to_string()),
            None => (String::new(), "defaults".to_string()),
        };
        let mut value: toml::Table =
            toml::from_str(&text).map_err(|e| ConfigError::Parse { where_: where_.clone(), message: e.to_string() })?;
        for o in overrides {
            let (key, raw) = o.split_once('=').ok_or_else(|| ConfigError::BadOverride(o.clone()))?;
            let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(raw.to_string()));
            let mut table = &mut value;
            let parts: Vec<&str> = key.trim().split('.').collect();
            for part in &parts[..parts.len() - 1] {
                table = table
                    .entry(part.to_string())
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                    .as_table_mut()
                    .ok_or_else(|| ConfigError::BadOverride(o.clone()))?;
            }
            table.insert(parts[parts.len() - 1].to_string(), parsed);
        }
        let where_ = if overrides.is_empty() { where_ } else { format!("{where_} with --set overrides") };
        let config: TrainConfig =
            value.try_into().map_err(|e: toml::de::Error| ConfigError::Parse { where_, message: e.to_string() })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let range = |ok: bool, field: &'static str, message: &str| {
            if ok {
                Ok(())
            } else {
                Err(ConfigError::OutOfRange { field, message: message.to_string() })
            }
        };
        let t = &self.data.task;
        range((2..=64).contains(&t.way), "data.task.way", "2 to 64")?;
        range((1..=256).contains(&t.shot), "data.task.shot", "1 to 256")?;
        range((1..=256).contains(&t.query), "data.task.query", "1 to 256")?;
        let m = &self.model;
        range((1..=MAX_GLIMPSES).contains(&m.glimpses), "model.glimpses", "1 to 16")?;
        range(m.filters >= 1 && m.filters <= 512, "model.filters", "1 to 512")?;
        range((1..=8).contains(&m.blocks), "model.blocks", "1 to 8")?;
        range((1..=MAX_LAYER_SIZE).contains(&m.hidden), "model.hidden", "1 to 4096")?;
        range((1..=MAX_LAYER_SIZE).contains(&m.move_embedding), "model.move_embedding", "1 to 4096")?;
        range((1..=MAX_LAYER_SIZE).contains(&m.fusion), "model.fusion", "1 to 4096")?;
        range(self.adaptation.steps <= 20, "adaptation.steps", "0 to 20")?;
        range(self.adaptation.initial_step_size.is_finite(), "adaptation.initial_step_size", "finite")?;
        let a = &self.adaptation;
        let all = a.variant == crate::learner::Variant::AllParameters;
        range(a.inner_rate.is_finite() && a.inner_rate > 0.0, "adaptation.inner_rate", "finite, > 0")?;
        range(
            all || a.first_order,
            "adaptation.first_order",
            "only the all-parameter variant has a first-order form (the heads' closed-form steps are always differentiated)",
        )?;
        range(
            !all || self.optim.objective == Objective::Meta,
            "adaptation.variant",
            "all-parameters is a meta-learning variant (optim.objective = meta)",
        )?;
        range(!a.learn_inner_rates || all, "adaptation.learn_inner_rates", "only with the all-parameter variant")?;
        let scale_ok = a.initial_embedding_scale.is_finite() && a.initial_embedding_scale > 0.0;
        range(scale_ok, "adaptation.initial_embedding_scale", "finite, > 0")?;
        range(
            a.embedding == crate::learner::EmbeddingKind::State || (self.optim.objective == Objective::Meta && !all),
            "adaptation.embedding",
            "a normalised head is the deployable variant's (optim.objective = meta, adaptation.variant = heads)",
        )?;
        range(!all || self.loss.lookahead == 0.0, "loss.lookahead", "not with the all-parameter variant")?;
        range(a.fine_tune_rate.is_finite() && a.fine_tune_rate > 0.0, "adaptation.fine_tune_rate", "finite, > 0")?;
        let fine_tune_ok = a.fine_tune_iterations <= crate::head::MAX_FINE_TUNE_ITERATIONS;
        range(fine_tune_ok, "adaptation.fine_tune_iterations", "0 to 10000")?;
        let l = &self.loss;
        range(l.reinforce.is_finite() && l.reinforce >= 0.0, "loss.reinforce", "finite, >= 0")?;
        range(l.entropy.is_finite() && l.entropy >= 0.0, "loss.entropy", "finite, >= 0")?;
        range(l.lookahead.is_finite() && l.lookahead >= 0.0, "loss.lookahead", "finite, >= 0")?;
        range((1..=1024).contains(&l.lookahead_objects), "loss.lookahead_objects", "1 to 1024")?;
        let temperature_ok = l.lookahead_temperature.is_finite() && l.lookahead_temperature >= 0.0;
        range(temperature_ok, "loss.lookahead_temperature", "finite, >= 0 (0 = the best move only)")?;
        let regress = l.lookahead_fit == LookaheadFit::Regress;
        range(
            !regress || l.lookahead_temperature > 0.0,
            "loss.lookahead_temperature",
            "> 0 with lookahead_fit = regress",
        )?;
        range(l.unknown.is_finite() && l.unknown >= 0.0, "loss.unknown", "finite, >= 0")?;
        range((1..=64).contains(&l.unknown_classes), "loss.unknown_classes", "1 to 64")?;
        let open = l.unknown > 0.0;
        range(
            !open || (self.optim.objective == Objective::Meta && !all),
            "loss.unknown",
            "the unknown-object term needs optim.objective = meta and adaptation.variant = heads",
        )?;
        range(
            !open || t.mode == metaview_runtime::data::episode::TaskMode::Category,
            "loss.unknown",
            "the unknown-object term needs category tasks (unknown objects are of further classes)",
        )?;
        let temperature_ok = l.contrastive_temperature.is_finite() && l.contrastive_temperature >= 0.01;
        range(temperature_ok, "loss.contrastive_temperature", "finite, >= 0.01")?;
        range(l.contrastive.is_finite() && l.contrastive >= 0.0, "loss.contrastive", "finite, >= 0")?;
        let pretraining = self.optim.objective == Objective::Contrastive;
        range(
            (l.contrastive == 0.0 && !pretraining) || (!all && !open && l.lookahead == 0.0),
            if pretraining { "optim.objective" } else { "loss.contrastive" },
            "the contrastive term goes with the heads variant, without the unknown-object and look-ahead terms",
        )?;
        let distill_ok = l.distill_temperature.is_finite() && l.distill_temperature >= 0.1;
        range(distill_ok, "loss.distill_temperature", "finite, >= 0.1")?;
        range(l.distill.is_finite() && l.distill >= 0.0, "loss.distill", "finite, >= 0")?;
        let taught = !self.optim.teacher.as_os_str().is_empty();
        range(
            (l.distill > 0.0) == taught && (!taught || self.optim.objective == Objective::ManyShot),
            "optim.teacher",
            "self-distillation needs a many-shot student (optim.objective = many-shot), a teacher and loss.distill > 0 together",
        )?;
        let o = &self.optim;
        let head_only = o.objective == Objective::PolicyHead;
        range(!head_only || l.lookahead > 0.0, "loss.lookahead", "> 0 with optim.objective = policy-head")?;
        let from = !o.init_from.as_os_str().is_empty();
        range(!head_only || from, "optim.init_from", "a trained run to fit the policy head of (policy-head)")?;
        range((1..=MAX_TASKS).contains(&o.tasks), "optim.tasks", "1 to 10^9")?;
        range((1..=MAX_TASKS_PER_BATCH).contains(&o.tasks_per_batch), "optim.tasks_per_batch", "1 to 1024")?;
        range(o.learning_rate.is_finite() && o.learning_rate > 0.0, "optim.learning_rate", "finite, > 0")?;
        range(o.weight_decay.is_finite() && o.weight_decay >= 0.0, "optim.weight_decay", "finite, >= 0")?;
        range(o.policy != MovePolicy::Greedy, "optim.policy", "sample, random or largest while training")?;
        range((1..=MAX_TASKS).contains(&o.validate_every), "optim.validate_every", "1 to 10^9")?;
        let validations_ok = o.tasks.div_ceil(o.validate_every.max(1)) <= MAX_VALIDATIONS;
        range(
            validations_ok,
            "optim.validate_every",
            "at most 100000 validations (optim.tasks / optim.validate_every)",
        )?;
        range(o.seed <= MAX_SEED, "optim.seed", "0 to 2^63 - 1")?;
        range(self.data.split_seed <= MAX_SEED, "data.split_seed", "0 to 2^63 - 1")?;
        range((1..=MAX_EVAL_TASKS).contains(&o.validation_tasks), "optim.validation_tasks", "1 to 10^6")?;
        range(o.average_tasks <= MAX_TASKS, "optim.average_tasks", "0 (off) to 10^9")?;
        range(!self.data.dataset.as_os_str().is_empty(), "data.dataset", "a dataset file is required")?;
        let fractions_ok = self.data.instance_fractions.iter().all(|f| (0.0..1.0).contains(f) && *f > 0.0);
        range(fractions_ok, "data.instance_fractions", "two fractions in (0, 1)")?;
        let intra = t.mode == metaview_runtime::data::episode::TaskMode::IntraInstance;
        range(!intra || !self.data.intra_class.is_empty(), "data.intra_class", "intra-instance tasks need a class")?;
        Ok(())
    }

    /// The configuration as TOML, for the run folder.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a configuration always encodes as TOML")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::LookaheadHorizon;

    #[test]
    fn a_conv4_config_is_written_as_before_and_other_block_counts_round_trip() {
        let conv4 = TrainConfig::default().to_toml();
        assert!(!conv4.contains("blocks"), "Conv4 configs keep their bytes (and hashes): {conv4}");
        let five = TrainConfig::load(None, &["data.dataset=\"d\"".into(), "model.blocks=5".into()]).unwrap();
        assert!(five.to_toml().contains("blocks = 5"));
        let again: TrainConfig = toml::from_str(&five.to_toml()).unwrap();
        assert_eq!(again.model.blocks, 5);
        let e = TrainConfig::load(None, &["data.dataset=\"d\"".into(), "model.blocks=9".into()]).unwrap_err();
        assert!(e.to_string().contains("model.blocks"), "{e}");
        assert!(!conv4.contains("form"), "{conv4}");
        let residual =
            TrainConfig::load(None, &["data.dataset=\"d\"".into(), "model.form=\"residual\"".into()]).unwrap();
        assert!(residual.to_toml().contains("form = \"residual\""));
        let again: TrainConfig = toml::from_str(&residual.to_toml()).unwrap();
        assert_eq!(again.model.form, crate::network::EncoderForm::Residual);
        let e = TrainConfig::load(None, &["data.dataset=\"d\"".into(), "model.form=\"dense\"".into()]).unwrap_err();
        assert!(e.to_string().contains("dense"), "{e}");
    }

    #[test]
    fn weight_averaging_is_written_only_when_on() {
        let off = TrainConfig::default().to_toml();
        assert!(!off.contains("average_tasks"), "{off}");
        let on = TrainConfig::load(None, &["data.dataset=\"d\"".into(), "optim.average_tasks=500".into()]).unwrap();
        assert!(on.to_toml().contains("average_tasks = 500"), "{}", on.to_toml());
        assert_eq!(toml::from_str::<TrainConfig>(&on.to_toml()).unwrap().optim.average_tasks, 500);
    }

    #[test]
    fn the_contrastive_term_is_written_only_when_on_and_refused_beside_the_other_terms() {
        let old = TrainConfig::default().to_toml();
        assert!(!old.contains("contrastive") && !old.contains("distill") && !old.contains("teacher"), "{old}");
        let student = ["optim.objective=\"many-shot\"", "optim.teacher=\"t\"", "loss.distill=1"];
        let mut sets = vec!["data.dataset=\"d\"".to_string()];
        sets.extend(student.map(String::from));
        assert!(TrainConfig::load(None, &sets).unwrap().to_toml().contains("teacher = \"t\""));
        let data = "data.dataset=\"d\"".to_string();
        let on = TrainConfig::load(None, &[data.clone(), "loss.contrastive=0.5".into()]).unwrap();
        let text = on.to_toml();
        assert!(text.contains("contrastive = 0.5") && !text.contains("contrastive_temperature"), "{text}");
        let pretraining = ["optim.objective=\"contrastive\"".to_string(), "loss.contrastive_temperature=0.2".into()];
        let c = TrainConfig::load(None, &[&[data.clone()][..], &pretraining].concat()).unwrap();
        assert_eq!(c.optim.objective, Objective::Contrastive);
        for (bad, field) in [
            (vec!["loss.contrastive=1".to_string(), "loss.unknown=0.5".into()], "loss.contrastive"),
            (vec![pretraining[0].clone(), "loss.lookahead=1".into()], "optim.objective"),
            (vec!["loss.contrastive_temperature=0".to_string()], "loss.contrastive_temperature"),
            (vec!["loss.contrastive=-1".to_string()], "loss.contrastive"),
            (vec!["loss.distill=1".to_string()], "optim.teacher"),
            (vec!["optim.teacher=\"t\"".to_string(), "loss.distill=1".into()], "optim.teacher"),
            (vec!["optim.objective=\"many-shot\"".to_string(), "optim.teacher=\"t\"".into()], "optim.teacher"),
            (vec!["loss.distill_temperature=0".to_string()], "loss.distill_temperature"),
        ] {
            let e = TrainConfig::load(None, &[&[data.clone()][..], &bad].concat()).unwrap_err();
            assert!(e.to_string().contains(field), "{bad:?}: {e}");
        }
    }

    #[test]
    fn defaults_are_the_papers_and_overrides_apply() {
        let c =
            TrainConfig::load(None, &["data.dataset=x.safetensors".into(), "optim.learning_rate=0.01".into()]).unwrap();
        assert_eq!(
            c.loss,
            LossWeights {
                reinforce: 10.0,
                entropy: 0.003,
                reward: crate::learner::Reward::Correct,
                lookahead: 0.0,
                lookahead_temperature: 0.0,
                lookahead_fit: LookaheadFit::Imitate,
                lookahead_horizon: LookaheadHorizon::NextGlimpse,
                lookahead_shapes_state: true,
                lookahead_objects: 5,
                unknown: 0.0,
                unknown_classes: 1,
                contrastive: 0.0,
                contrastive_temperature: 0.1,
                distill: 0.0,
                distill_temperature: 4.0,
            }
        );
        assert_eq!(c.optim.tasks_per_batch, 2);
        assert_eq!(c.optim.learning_rate, 0.01);
        assert_eq!(c.model.glimpses, 3);
        assert_eq!(c.data.dataset, PathBuf::from("x.safetensors"));
        // The written form reads back to the same configuration.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, c.to_toml()).unwrap();
        assert_eq!(TrainConfig::load(Some(&path), &[]).unwrap(), c);
    }

    #[test]
    fn bad_fields_are_named() {
        let d = "data.dataset=x".to_string();
        let e = TrainConfig::load(None, &[d.clone(), "optim.learnig_rate=0.1".into()]).unwrap_err();
        assert!(e.to_string().contains("learnig_rate"), "{e}");
        let e = TrainConfig::load(None, &[d.clone(), "model.glimpses=0".into()]).unwrap_err();
        assert!(e.to_string().contains("model.glimpses"), "{e}");
        let e = TrainConfig::load(None, &[d.clone(), "data.task.mode=\"sideways\"".into()]).unwrap_err();
        assert!(e.to_string().contains("sideways"), "{e}");
        let e = TrainConfig::load(None, &[d.clone(), "optim.policy=greedy".into()]).unwrap_err();
        assert!(e.to_string().contains("optim.policy"), "{e}");
        let e = TrainConfig::load(None, &[d.clone(), "loss.lookahead_fit=\"regress\"".into()]).unwrap_err();
        assert!(e.to_string().contains("loss.lookahead_temperature"), "{e}");
        let e = TrainConfig::load(None, &[d.clone(), "optim.objective=\"policy-head\"".into()]).unwrap_err();
        assert!(e.to_string().contains("loss.lookahead"), "{e}");
        let head_only = ["optim.objective=\"policy-head\"".into(), "loss.lookahead=1.0".into()];
        let e = TrainConfig::load(None, &[[d.clone()].as_slice(), &head_only].concat()).unwrap_err();
        assert!(e.to_string().contains("optim.init_from"), "{e}");
        let normalised = "adaptation.embedding=\"normalised\"";
        for (refused, needle) in [
            (["loss.unknown=0.5", "optim.objective=\"many-shot\""], "loss.unknown"),
            (["loss.unknown=0.5", "adaptation.variant=\"all-parameters\""], "loss.unknown"),
            (["loss.unknown=0.5", "data.task.mode=\"intra-instance\""], "loss.unknown"),
            ([normalised, "optim.objective=\"many-shot\""], "adaptation.embedding"),
            ([normalised, "adaptation.variant=\"all-parameters\""], "adaptation.embedding"),
            ([normalised, "adaptation.initial_embedding_scale=0.0"], "adaptation.initial_embedding_scale"),
            (["adaptation.first_order=false", "adaptation.variant=\"heads\""], "adaptation.first_order"),
        ] {
            let sets: Vec<String> = [d.clone()].into_iter().chain(refused.map(String::from)).collect();
            let e = TrainConfig::load(None, &sets).unwrap_err();
            assert!(e.to_string().contains(needle), "{refused:?}: {e}");
        }
        let second_order = ["adaptation.variant=\"all-parameters\"".into(), "adaptation.first_order=false".into()];
        let c = TrainConfig::load(None, &[[d.clone()].as_slice(), &second_order].concat()).unwrap();
        assert!(c.adaptation.second_order(), "the all-parameter variant has a second-order form");
        let e = TrainConfig::load(None, &[d.clone(), "loss.unknown_classes=0".into()]).unwrap_err();
        assert!(e.to_string().contains("loss.unknown_classes"), "{e}");
        assert!(TrainConfig::load(None, &[]).is_err(), "a dataset is required");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "[optim]\ntasks = -3\n").unwrap();
        let e = TrainConfig::load(Some(&path), &[]).unwrap_err();
        assert!(e.to_string().contains("c.toml"), "{e}");
    }

    #[test]
    fn every_size_and_count_has_an_upper_bound() {
        let d = "data.dataset=x".to_string();
        for (set, field) in [
            ("model.fusion=1000000000", "model.fusion"),
            ("model.move_embedding=1000000000", "model.move_embedding"),
            ("model.hidden=4097", "model.hidden"),
            ("model.glimpses=17", "model.glimpses"),
            ("optim.validation_tasks=1000000000", "optim.validation_tasks"),
            ("optim.tasks=1000000001", "optim.tasks"),
            ("optim.tasks=9223372036854775807", "optim.tasks"),
            ("optim.tasks_per_batch=1025", "optim.tasks_per_batch"),
            ("optim.validate_every=1000000001", "optim.validate_every"),
            ("optim.average_tasks=1000000001", "optim.average_tasks"),
            ("adaptation.fine_tune_iterations=1000000000000", "adaptation.fine_tune_iterations"),
            ("adaptation.steps=21", "adaptation.steps"),
            ("loss.lookahead_objects=1025", "loss.lookahead_objects"),
            ("loss.unknown_classes=65", "loss.unknown_classes"),
            ("data.task.way=65", "data.task.way"),
            ("data.task.shot=257", "data.task.shot"),
            ("data.task.query=257", "data.task.query"),
        ] {
            let e = TrainConfig::load(None, &[d.clone(), set.into()]).unwrap_err().to_string();
            assert!(e.contains(field), "{set}: {e}");
        }
        // One validation per task over 10^6 tasks: more rows than a checkpoint's header keeps.
        let sets = [d.clone(), "optim.tasks=1000000".into(), "optim.validate_every=1".into()];
        let e = TrainConfig::load(None, &sets).unwrap_err().to_string();
        assert!(e.contains("optim.validate_every") && e.contains("validations"), "{e}");
        // The largest accepted values load, and their TOML reads back.
        let most = [
            d.clone(),
            "optim.tasks=1000000000".into(),
            "optim.validate_every=10000".into(),
            "adaptation.fine_tune_iterations=10000".into(),
        ];
        let c = TrainConfig::load(None, &most).unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&c.to_toml()).unwrap(), c);
        // Values TOML could not write back are refused when a configuration is made in code
        // (`--tasks`) too.
        let mut c = TrainConfig::load(None, &[d.clone()]).unwrap();
        for (field, set) in [
            ("optim.tasks", (|c: &mut TrainConfig| c.optim.tasks = u64::MAX) as fn(&mut TrainConfig)),
            ("optim.seed", |c| c.optim.seed = MAX_SEED + 1),
            ("data.split_seed", |c| c.data.split_seed = u64::MAX),
        ] {
            let mut bad = c.clone();
            set(&mut bad);
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        c.optim.seed = MAX_SEED;
        c.validate().unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&c.to_toml()).unwrap(), c);
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_or_an_oversized_file_as_the_config_is_refused_without_waiting() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("config.toml");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let e = TrainConfig::load(Some(&fifo), &[]).unwrap_err().to_string();
        assert!(e.contains("config.toml") && e.contains("not a regular file"), "{e}");
        let big = dir.path().join("big.toml");
        std::fs::write(&big, vec![b' '; MAX_CONFIG_BYTES as usize + 1]).unwrap();
        let e = TrainConfig::load(Some(&big), &[]).unwrap_err().to_string();
        assert!(e.contains("big.toml") && e.contains("above the limit"), "{e}");
        let e = TrainConfig::load(Some(&dir.path().join("missing.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("missing.toml") && e.contains("cannot read"), "{e}");
    }
}
