//! The policy state file against its documentation: a reader written from the format table at
//! the top of `shared/src/policy/file.rs` alone (not from the writer's code) parses a trained
//! learner's file to its last byte and finds the learner's own values in every field.

use smtgps_shared::policy::{Consolidation, Importance, PolicyConfig, PolicyLearner, TaskData};

/// Reads little-endian fields from the front of a byte slice.
struct Fields<'a>(&'a [u8]);

impl Fields<'_> {
    fn bytes(&mut self, n: usize) -> &[u8] {
        let (head, tail) = self.0.split_at(n);
        self.0 = tail;
        head
    }
    fn u8(&mut self) -> u8 {
        self.bytes(1)[0]
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.bytes(4).try_into().unwrap())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.bytes(8).try_into().unwrap())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.bytes(8).try_into().unwrap())
    }
    /// A "vec": a u64 length, then that many f64.
    fn vec(&mut self) -> Vec<f64> {
        let n = self.u64() as usize;
        (0..n).map(|_| self.f64()).collect()
    }
}

#[test]
fn a_reader_written_from_the_format_table_reads_every_field() {
    let config = PolicyConfig {
        hidden: vec![7, 5],
        steps_per_task: 5,
        batch_size: 4,
        ewc_lambda: 0.25,
        task_lambdas: vec![0.5, 2.0],
        fisher_floor: 0.01,
        relabel_radius: 0.3,
        lwf_lambda: 0.125,
        importance: Importance::Mas,
        consolidation: Consolidation::Online,
        online_gamma: 0.75,
        gpm_threshold: 0.9,
        gpm_from_layer: 0,
        input_scale: vec![2.0, 0.5],
        input_offset: vec![0.1, -0.2],
        seed: 42,
        ..PolicyConfig::default()
    };
    let mut learner = PolicyLearner::new(2, 1, config.clone()).unwrap();
    let obs: Vec<f64> = (0..20).map(|i| (i as f64 * 0.3).sin()).collect();
    let targets: Vec<f64> = (0..10).map(|i| (i as f64 * 0.7).cos()).collect();
    let data = TaskData::new(2, 1, obs, targets, vec![3.0; 10]).unwrap();
    learner.train_task(&data).unwrap();
    learner.train_task(&data).unwrap();
    let bytes = learner.to_bytes();

    let mut r = Fields(&bytes);
    assert_eq!(r.bytes(8), b"SMTGPSPL", "magic");
    assert_eq!(r.u32(), 8, "version");
    let count = r.u64() as usize;
    let sizes: Vec<usize> = (0..count).map(|_| r.u64() as usize).collect();
    assert_eq!(sizes, [2, 7, 5, 1], "layer sizes");
    assert_eq!(r.u8(), 0, "mode: SMT-GPS");
    assert_eq!(r.u64(), 42, "seed");
    assert_eq!(r.u8(), 0, "features: state");
    assert_eq!(r.u64(), 2, "dX of the state");
    assert_eq!(r.vec(), config.input_scale, "input_scale");
    assert_eq!(r.vec(), config.input_offset, "input_offset");
    // Training extras.
    assert_eq!(r.f64(), 0.01, "fisher_floor");
    assert_eq!(r.f64(), config.lr_final_fraction, "lr_final_fraction");
    assert_eq!(r.u8(), 0, "activation: ReLU");
    assert_eq!(r.u64(), config.relabel_rounds as u64, "relabel_rounds");
    assert_eq!(r.u64(), config.relabel_rollouts as u64, "relabel_rollouts");
    assert_eq!(r.f64(), config.relabel_noise, "relabel_noise");
    assert_eq!(r.u64(), config.relabel_steps as u64, "relabel_steps");
    assert_eq!(r.u8(), 0, "relabel_time: clock");
    assert_eq!(r.f64(), 0.125, "lwf_lambda");
    assert_eq!(r.f64(), 0.3, "relabel_radius");
    assert_eq!(r.u8(), 1, "importance: mas");
    assert_eq!(r.u8(), 1, "consolidation: online");
    assert_eq!(r.f64(), 0.75, "online_gamma");
    assert_eq!(r.f64(), config.si_damping, "si_damping");
    assert_eq!(r.f64(), 0.9, "gpm_threshold");
    assert_eq!(r.u64(), 0, "gpm_from_layer");
    // Hyperparameters.
    let h: Vec<f64> = (0..7).map(|_| r.f64()).collect();
    assert_eq!(
        h,
        [
            config.init_std,
            config.weight_decay,
            config.lr,
            config.beta1,
            config.beta2,
            config.eps,
            0.25
        ],
        "init_std, weight_decay, lr, beta1, beta2, eps, ewc_lambda"
    );
    assert_eq!(r.u64(), 4, "batch_size");
    assert_eq!(r.u64(), 5, "steps_per_task");
    assert_eq!(r.vec(), [0.5, 2.0], "task_lambdas");
    // Normalisation, θ, policy variance, Adam.
    assert_eq!(r.u8(), 1, "a normalisation follows");
    let n = learner.normalization().unwrap();
    assert_eq!(r.vec(), n.scale, "normalisation scale");
    assert_eq!(r.vec(), n.bias, "normalisation bias");
    assert_eq!(r.vec(), learner.theta(), "θ");
    assert_eq!(r.vec(), learner.policy_variance(), "policy variance");
    assert_eq!(r.u64(), learner.optimizer().step, "Adam step");
    assert_eq!(r.vec(), learner.optimizer().m, "Adam m");
    assert_eq!(r.vec(), learner.optimizer().v, "Adam v");
    // Anchors: λ_i, floor, θ_i, F_i each.
    assert_eq!(r.u64(), 2, "anchor count");
    for (i, a) in learner.anchors().iter().enumerate() {
        assert_eq!(r.f64(), a.lambda, "anchor {i} λ");
        assert_eq!(r.f64(), a.floor, "anchor {i} floor");
        assert_eq!(r.vec(), a.theta, "anchor {i} θ");
        assert_eq!(r.vec(), a.fisher, "anchor {i} F");
    }
    assert_eq!(learner.anchors()[1].lambda, 2.0, "task_lambdas apply");
    // Gradient Projection Memory: per layer its dimension n_in + 1 and its columns.
    assert_eq!(r.u64(), 3, "projection memory layers");
    for (l, k) in learner.memory_ranks().into_iter().enumerate() {
        let dim = [3, 8, 6][l];
        assert_eq!(r.u64(), dim as u64, "layer {l} dimension");
        assert_eq!(r.vec().len(), k * dim, "layer {l} columns");
    }
    assert!(
        learner.memory_ranks().iter().any(|&k| k > 0),
        "a basis is kept"
    );
    assert!(r.0.is_empty(), "{} bytes follow the anchors", r.0.len());
    // And back: the importance is what the loaded learner's next anchor takes.
    let loaded = PolicyLearner::from_bytes(&bytes, None).unwrap();
    assert_eq!(loaded.config().importance, Importance::Mas);
    assert_eq!(loaded.config().consolidation, Consolidation::Online);
    assert_eq!(loaded.config().online_gamma, 0.75);
    assert_eq!(loaded, learner, "the projection memory reads back");
}
