#!/usr/bin/env python3
"""SAC on Meta-World's own reward, in PyTorch: a learning-curve reference
for `roved train --set 'run.method="sac-gt"'`.

It runs the schedule of a roved sac-gt run with an independent SAC: the
update is reference_torch.Sac (B-Pref's update, Adam 1e-4, 3 hidden layers
of 256, learned temperature from 0.1, target entropy -|A|, Polyak 5e-3
every 2 updates), on the same environments (roved_env.Env, the module the
actor loads, seeded as a roved run of the same seed seeds them; `--env-seed`
seeds them apart from the networks, noise and batches):

- `--seed-steps` uniformly random actions, then actions sampled from the
  policy, whose weights the actor takes every `--publish-every` updates
  (roved's `sac.publish_every`; 1 acts with the current policy);
- from the end of the random steps on, one update per env step on a batch
  of `--batch` transitions drawn uniformly from all transitions so far;
  the target bootstraps through time-limit ends (only `terminated` stops
  it);
- every `--eval-every` steps, `--eval-episodes` episodes with the mean
  action tanh(mu) of the actor's weights on an env seeded env seed +
  1,000,003; an episode succeeds if info['success'] was ever 1.

`--init` sets how every Linear layer starts: `torch` (PyTorch's default)
or `orthogonal` (B-Pref's weight_init: orthogonal weights, zero biases).

`--reward-from runs/<run>` trains SAC on a roved run's final learned reward
instead of Meta-World's: the ensemble mean of the reward models in the run's
checkpoints/latest (LeakyReLU hidden layers, tanh output, on [obs, action]),
fixed from the first step. The evaluation still scores the true success and
return. `--reward-scale` multiplies whichever reward SAC trains on, as
roved's `sac.reward_scale` does.

Prints one CSV line per evaluation: env_steps,success_rate,mean_return
(and cross_success_rate,cross_mean_return with `--cross-eval-seed`: the
same policy on another seed's evaluation episodes).
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "..", "sim", "python"))
sys.path.insert(0, os.path.join(HERE, "..", "..", "..", "deploy"))

import reference_torch  # noqa: E402
from roved_env import Env  # noqa: E402
from decisions import learned_reward, reward_members  # noqa: E402


def obs_of(raw):
    return np.frombuffer(raw, dtype=np.float32)


def act(env, action):
    raw, reward, terminated, truncated, success = env.step(np.asarray(action, dtype=np.float32).tobytes())
    return obs_of(raw), reward, terminated, truncated, success


def evaluate(actor, env, episodes):
    successes, returns = 0, 0.0
    for _ in range(episodes):
        obs, success = obs_of(env.reset()), False
        while True:
            with torch.no_grad():
                action = actor.mean_action(torch.from_numpy(obs.copy()).unsqueeze(0))[0].numpy()
            obs, reward, terminated, truncated, s = act(env, action)
            returns += reward
            success |= s > 0.0
            if terminated or truncated:
                break
        successes += int(success)
    return successes / episodes, returns / episodes


def orthogonal(module):
    for m in module.modules():
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.orthogonal_(m.weight)
            torch.nn.init.zeros_(m.bias)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="drawer-close-v3")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--env-seed", type=int, help="seed of the environments (default: --seed); the networks, noise and batches follow --seed")
    ap.add_argument("--cross-eval-seed", type=int,
                    help="also evaluate each time on the evaluation episodes of this env seed (two more CSV columns)")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--seed-steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--publish-every", type=int, default=250)
    ap.add_argument("--eval-every", type=int, default=2500)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--init", choices=["torch", "orthogonal"], default="torch")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reward-from", metavar="RUN", help="train on this roved run's final learned reward, fixed")
    ap.add_argument("--reward-scale", type=float, default=1.0, help="multiply the reward SAC trains on (default 1)")
    args = ap.parse_args()
    for flag in ("steps", "batch", "publish_every", "eval_every", "eval_episodes", "threads"):
        if getattr(args, flag) < 1:
            ap.error(f"--{flag.replace('_', '-')} must be at least 1")
    if not (np.isfinite(args.reward_scale) and args.reward_scale > 0):
        ap.error("--reward-scale must be a positive number")
    members = None if args.reward_from is None else reward_members(args.reward_from)

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env_seed = args.seed if args.env_seed is None else args.env_seed
    env = Env(args.task, env_seed, False)
    eval_env = Env(args.task, env_seed + 1_000_003, False)
    cross_env = None if args.cross_eval_seed is None else Env(args.task, args.cross_eval_seed + 1_000_003, False)
    if (env.obs_dim, env.action_dim) != (reference_torch.OBS, reference_torch.ACT):
        sys.exit(f"{args.task}: obs {env.obs_dim}, action {env.action_dim}; reference_torch is built for {reference_torch.OBS}, {reference_torch.ACT}")

    sac = reference_torch.Sac()
    if args.init == "orthogonal":
        orthogonal(sac.actor)
        orthogonal(sac.critic)
        sac.target.load_state_dict(sac.critic.state_dict())
    behaviour = reference_torch.Actor()
    behaviour.load_state_dict(sac.actor.state_dict())
    n = args.steps
    buf_obs = np.zeros((n, env.obs_dim), np.float32)
    buf_next = np.zeros((n, env.obs_dim), np.float32)
    buf_act = np.zeros((n, env.action_dim), np.float32)
    buf_rew = np.zeros((n, 1), np.float32)
    buf_not_done = np.zeros((n, 1), np.float32)

    print("env_steps,success_rate,mean_return" + ("" if cross_env is None else ",cross_success_rate,cross_mean_return"), flush=True)
    started = time.time()
    obs, updates = obs_of(env.reset()), 0
    for step in range(n):
        if step < args.seed_steps:
            action = rng.uniform(-1.0, 1.0, env.action_dim).astype(np.float32)
        else:
            with torch.no_grad():
                action = behaviour.sample(torch.from_numpy(obs.copy()).unsqueeze(0))[0][0].numpy()
        next_obs, reward, terminated, truncated, _ = act(env, action)
        if members is not None:
            reward = float(learned_reward(members, np.concatenate([obs, action])[None, :])[0])
        buf_obs[step], buf_act[step], buf_rew[step], buf_next[step] = obs, action, reward * args.reward_scale, next_obs
        buf_not_done[step] = 0.0 if terminated else 1.0
        obs = obs_of(env.reset()) if terminated or truncated else next_obs

        if step + 1 >= args.seed_steps:
            idx = rng.integers(0, step + 1, args.batch)
            sac.update(*(torch.from_numpy(b[idx]) for b in (buf_obs, buf_act, buf_rew, buf_next, buf_not_done)))
            updates += 1
            if updates % args.publish_every == 0:
                behaviour.load_state_dict(sac.actor.state_dict())
        if (step + 1) % args.eval_every == 0:
            rate, ret = evaluate(behaviour, eval_env, args.eval_episodes)
            line = f"{step + 1},{rate:.2f},{ret:.1f}"
            if cross_env is not None:
                rate, ret = evaluate(behaviour, cross_env, args.eval_episodes)
                line += f",{rate:.2f},{ret:.1f}"
            print(line, flush=True)
    print(f"# {n} env steps, {updates} updates, {time.time() - started:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
