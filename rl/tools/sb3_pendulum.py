"""Stable-Baselines3 PPO on Pendulum-v1 with the rl-baselines3-zoo settings, timed.

The reference for `cargo run --release -p ucnc-rl --example pendulum` (RESULTS.md section 1):
    pip install stable-baselines3 gymnasium
    python3 rl/tools/sb3_pendulum.py --steps 100000 --seed 0 --threads 2
prints the training wall-clock and the mean deterministic return over 10 episodes.
"""
import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

p = argparse.ArgumentParser()
p.add_argument("--steps", type=int, default=100_000)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--threads", type=int, default=2)
a = p.parse_args()
torch.set_num_threads(a.threads)

# rl-baselines3-zoo hyperparams/ppo.yml, Pendulum-v1.
env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=4, seed=a.seed), gamma=0.9)
model = PPO(
    "MlpPolicy",
    env,
    n_steps=1024,
    gae_lambda=0.95,
    gamma=0.9,
    n_epochs=10,
    ent_coef=0.0,
    learning_rate=1e-3,
    clip_range=0.2,
    use_sde=True,
    sde_sample_freq=4,
    seed=a.seed,
    device="cpu",
    verbose=0,
)
t0 = time.time()
model.learn(total_timesteps=a.steps)
wall = time.time() - t0

env.training = False
env.norm_reward = False
returns = []
for ep in range(10):
    e = gym.make("Pendulum-v1")
    obs, _ = e.reset(seed=1_000_000 + ep)
    total, done = 0.0, False
    while not done:
        o = env.normalize_obs(obs[None, :])
        act, _ = model.predict(o, deterministic=True)
        obs, r, term, trunc, _ = e.step(act[0])
        total += r
        done = term or trunc
    returns.append(total)
print(f"sb3 ppo pendulum steps {a.steps} seed {a.seed} threads {a.threads} train wall {wall:.1f} s mean return {np.mean(returns):.1f}")
