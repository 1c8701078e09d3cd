// Scratch learnability probe (not part of the toolkit).
use mimalloc::MiMalloc;
#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;
use examples::RlRaceEnv;
use quadsim::{ConditioningSampling, EnvConfig, RaceVecEnv, TrackSource, BuiltinTrack};
use rl::{PpoConfig, Trainer, TrainOptions, VecEnv};
use rl::mlp::{Activation, MlpPolicy, MlpValue};

fn main() {
    std::env::set_var("RAYON_NUM_THREADS", "2");
    let args: Vec<String> = std::env::args().collect();
    let steps: u64 = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(2_000_000);
    let track = args.get(2).cloned().unwrap_or("split-s".into());
    let mut cfg = EnvConfig::default();
    cfg.track = match track.as_str() { "square" => TrackSource::Builtin(BuiltinTrack::Square), _ => TrackSource::Builtin(BuiltinTrack::SplitS) };
    cfg.conditioning.sampling = ConditioningSampling::Fixed { twr: 4.5, view_offset_deg: 0.0 };
    let venv = RaceVecEnv::new(cfg, 100).unwrap();
    let mut env = RlRaceEnv::new(venv);
    let spec = env.spec();
    println!("{spec:?}");
    let policy = MlpPolicy::new(spec.obs_dim, spec.cond_dim, 4, &[128, 128], Activation::Relu, -0.5, 1).unwrap();
    let value = MlpValue::new(spec.obs_dim, spec.cond_dim, &[512, 512], Activation::Relu, 2).unwrap();
    let mut ppo = PpoConfig::default();
    ppo.n_steps = 250; ppo.n_epochs = 5; ppo.num_minibatches = 5;
    let mut tr = Trainer::new(ppo, policy, value, spec, 7).unwrap();
    let opts = TrainOptions { metrics_path: Some("/tmp/probe_metrics.jsonl".into()), progress_bar: false, ..Default::default() };
    let s = tr.train(&mut env, steps, &opts).unwrap();
    println!("{:?}", s.last);
}
