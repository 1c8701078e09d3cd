//! A toy car with two knobs (target speed, m/s, and target lateral offset, m): a `film*-c`
//! policy conditioned on both (continuous, no bins), deployed in batch, trained briefly with
//! PPO on a home-made environment, saved and loaded.

use ucnc_film::CondRange;
use ucnc_policies::{
    Architecture, ConditioningSpec, DeployPolicy, ForwardBackend, Policy, PolicyConfig,
    ValueConfig, ValueNet,
};
use ucnc_rl::{Env, EnvError, PpoConfig, Step, TrainOptions, Trainer, VecEnv, VecEnvAdapter};

const SPEED: CondRange = CondRange::new(0.5, 2.0);
const OFFSET: CondRange = CondRange::new(-1.0, 1.0);

/// Speed `v` and lateral offset `y` follow `a = (throttle, steer)`; the knobs are the targets.
struct Car {
    state: u64,
    v: f32,
    y: f32,
    t: u32,
    knobs: [f32; 2],
}

impl Car {
    /// A uniform number in `[0, 1)` from a 64-bit LCG (Knuth's MMIX constants).
    fn uniform(&mut self) -> f32 {
        self.state = self
            .state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.state >> 40) as f32 / (1u64 << 24) as f32
    }
}

impl Env for Car {
    fn obs_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn cond_dim(&self) -> usize {
        2
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.state = s;
        }
        self.v = self.uniform();
        self.y = self.uniform() - 0.5;
        self.knobs = [
            SPEED.lo + (SPEED.hi - SPEED.lo) * self.uniform(),
            OFFSET.lo + (OFFSET.hi - OFFSET.lo) * self.uniform(),
        ];
        self.t = 0;
        obs.copy_from_slice(&[self.v, self.y]);
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        if action.iter().any(|a| !a.is_finite()) {
            return Err(EnvError::Invalid("non-finite action".into()));
        }
        let (throttle, steer) = (action[0].clamp(-1.0, 1.0), action[1].clamp(-1.0, 1.0));
        self.v += 0.05 * (2.0 * throttle - 0.5 * self.v);
        self.y += 0.05 * steer;
        self.t += 1;
        obs.copy_from_slice(&[self.v, self.y]);
        let (ev, ey) = (self.v - self.knobs[0], self.y - self.knobs[1]);
        Ok(Step {
            reward: -ev * ev - ey * ey,
            terminated: false,
            truncated: self.t >= 50,
        })
    }
    fn write_conditioning(&self, cond: &mut [f32]) {
        cond.copy_from_slice(&self.knobs);
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Two continuous knobs: no bins needed.
    let knobs = ConditioningSpec::continuous(vec![SPEED, OFFSET]);
    let pcfg = PolicyConfig::new(Architecture::FilmStarC, 2, 2, knobs).with_hidden(16);
    pcfg.validate()?;
    let mut policy = Policy::new(&pcfg, 3)?;
    policy.set_forward_backend(ForwardBackend::Fused);
    let mut value = ValueNet::new(&ValueConfig::for_policy(&pcfg).with_hidden(32), 4)?;
    value.set_forward_backend(ForwardBackend::Fused);

    // Batch deployment equals per-row deployment.
    let mut deploy = DeployPolicy::from_policy(&policy)?;
    let obs = [0.1f32, 0.0, 0.5, -0.2, 1.0, 0.3];
    let cond = [0.5f32, -1.0, 1.25, 0.0, 2.0, 1.0];
    let mut batch = [0f32; 6];
    deploy.act_batch(&obs, &cond, &mut batch)?;
    for r in 0..3 {
        let mut one = [0f32; 2];
        deploy.act(&obs[2 * r..2 * r + 2], &cond[2 * r..2 * r + 2], &mut one)?;
        assert_eq!(one, batch[2 * r..2 * r + 2], "row {r}");
    }
    println!("act_batch equals act for 3 rows");

    // Brief PPO on the home-made env.
    let cars = (0..8)
        .map(|_| Car {
            state: 0,
            v: 0.0,
            y: 0.0,
            t: 0,
            knobs: [0.0; 2],
        })
        .collect();
    let mut env = VecEnvAdapter::new(cars)?;
    let ppo = PpoConfig {
        n_steps: 64,
        num_minibatches: 4,
        n_epochs: 4,
        ..PpoConfig::default()
    };
    let mut trainer = Trainer::new(ppo, policy, value, env.spec(), 0)?;
    let summary = trainer.train(&mut env, 8 * 64 * 4, &TrainOptions::default())?;
    println!("trained {} updates", summary.updates);
    assert!(
        env.step(&[0.0; 3]).is_err(),
        "a wrong action length is an error"
    );

    // Save, load, deploy the trained policy in batch.
    let path = std::env::temp_dir().join(format!(
        "ucnc_downstream_{}.safetensors",
        std::process::id()
    ));
    trainer.policy().save(&path)?;
    let mut loaded = DeployPolicy::load(&path)?;
    std::fs::remove_file(&path)?;
    let mut trained = DeployPolicy::from_policy(trainer.policy())?;
    let (mut a, mut b) = ([0f32; 6], [0f32; 6]);
    trained.act_batch(&obs, &cond, &mut a)?;
    loaded.act_batch(&obs, &cond, &mut b)?;
    assert_eq!(a, b, "loaded policy acts as the trained one");
    println!("downstream ok: two-knob policy built, deployed in batch, trained {} updates, saved and loaded", summary.updates);
    Ok(())
}
