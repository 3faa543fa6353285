#!/usr/bin/env python3
"""PyTorch reference of roved-learner-bench's three workloads.

The same work as the roved learner, written the way B-Pref writes it in
PyTorch (SAC: DiagGaussianActor + DoubleQCritic + learned temperature;
reward: an ensemble of MLPs with the Bradley-Terry cross-entropy), with the
paper's sizes:

- one SAC update: batch 512, obs 39, action 4, actor 39-256x3-8, twin
  critics 43-256x3-1 with Polyak targets, Adam 1e-4, every part of the
  update (critic, actor, temperature, target) each time;
- one reward-ensemble step: 3 members 43-256x3-1 (LeakyReLU, tanh), 128
  pairs of two 50-step segments (12,800 rows per member) gathered from a
  buffer of 1,000 pairs, Adam 3e-4;
- relabelling 100,000 transitions with the ensemble mean, 10,000 at a time.

The target computation runs under torch.no_grad() (B-Pref builds and
detaches a graph there; no_grad is the faster, stricter reference).

Prints one JSON object: ms per operation (median of --reps) per workload;
with --serve it times one workload per request instead, so that
`roved-learner-bench --torch <python>` can alternate it with roved's
engines on the same thread count.
"""
import argparse
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

OBS, ACT, HIDDEN, LAYERS = 39, 4, 256, 3
BATCH, GAMMA, TAU = 512, 0.99, 0.005
LOG_STD = (-5.0, 2.0)


def mlp(inp, out, act=nn.ReLU, out_act=None):
    mods, d = [], inp
    for _ in range(LAYERS):
        mods += [nn.Linear(d, HIDDEN), act()]
        d = HIDDEN
    mods.append(nn.Linear(d, out))
    if out_act is not None:
        mods.append(out_act())
    return nn.Sequential(*mods)


class Actor(nn.Module):
    def __init__(self):
        super().__init__()
        self.trunk = mlp(OBS, 2 * ACT)

    def mean_action(self, obs):
        """The deterministic action tanh(mu), as evaluation takes it."""
        mu, _ = self.trunk(obs).chunk(2, dim=-1)
        return torch.tanh(mu)

    def sample(self, obs):
        mu, log_std = self.trunk(obs).chunk(2, dim=-1)
        lo, hi = LOG_STD
        log_std = lo + 0.5 * (hi - lo) * (torch.tanh(log_std) + 1)
        std = log_std.exp()
        eps = torch.randn_like(mu)
        u = mu + std * eps
        action = torch.tanh(u)
        log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = log_prob - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return action, log_prob.sum(-1, keepdim=True)


class DoubleQ(nn.Module):
    def __init__(self):
        super().__init__()
        self.q1, self.q2 = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)

    def forward(self, obs, action):
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x), self.q2(x)


class Sac:
    def __init__(self):
        self.actor, self.critic, self.target = Actor(), DoubleQ(), DoubleQ()
        self.target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-4)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=1e-4)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=1e-4)
        self.target_entropy = -ACT
        self.step = 0

    def update(self, obs, action, reward, next_obs, not_done):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_action, log_prob = self.actor.sample(next_obs)
            tq1, tq2 = self.target(next_obs, next_action)
            target_q = reward + not_done * GAMMA * (torch.min(tq1, tq2) - alpha * log_prob)
        q1, q2 = self.critic(obs, action)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        new_action, log_prob = self.actor.sample(obs)
        aq1, aq2 = self.critic(obs, new_action)
        actor_loss = (alpha * log_prob - torch.min(aq1, aq2)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        alpha_loss = (self.log_alpha.exp() * (-log_prob - self.target_entropy).detach()).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()

        if self.step % 2 == 0:
            with torch.no_grad():
                for p, tp in zip(self.critic.parameters(), self.target.parameters()):
                    tp.mul_(1 - TAU).add_(p, alpha=TAU)
        self.step += 1


def timed(fn, reps, warmup):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    times.sort()
    return 1e3 * times[len(times) // 2]


def workloads():
    """The three workloads as zero-argument callables (state carries over)."""
    sac = Sac()
    batches = [
        (torch.rand(BATCH, OBS) * 2 - 1, torch.rand(BATCH, ACT) * 2 - 1, torch.rand(BATCH, 1) * 2 - 1,
         torch.rand(BATCH, OBS) * 2 - 1, torch.ones(BATCH, 1))
        for _ in range(4)
    ]
    counter = iter(range(10**12))

    def sac_update():
        sac.update(*batches[next(counter) % 4])

    members = [mlp(OBS + ACT, 1, nn.LeakyReLU, nn.Tanh) for _ in range(3)]
    opts = [torch.optim.Adam(m.parameters(), lr=3e-4) for m in members]
    seg, pairs = 50, 1000
    left = torch.rand(pairs, seg, OBS + ACT) * 2 - 1
    right = torch.rand(pairs, seg, OBS + ACT) * 2 - 1
    labels = torch.randint(0, 2, (pairs,))

    def reward_step():
        loss = 0.0
        for m in members:
            idx = torch.randint(0, pairs, (128,))
            r1 = m(left[idx]).sum(dim=1)
            r2 = m(right[idx]).sum(dim=1)
            loss = loss + F.cross_entropy(torch.cat([r1, r2], dim=-1), labels[idx])
        for o in opts:
            o.zero_grad()
        (loss / len(members)).backward()
        for o in opts:
            o.step()

    rows = torch.rand(100_000, OBS + ACT) * 2 - 1

    def relabel_100k():
        with torch.no_grad():
            for chunk in rows.split(10_000):
                torch.stack([m(chunk) for m in members]).mean(0)

    return {"sac_update": sac_update, "reward_step": reward_step, "relabel_100k": relabel_100k}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--serve", action="store_true",
                    help="read lines `<workload> <reps>` on stdin, answer each with a JSON line {\"ms\": ...}")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    work = workloads()
    if args.serve:
        print(json.dumps({"torch_version": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
        for line in sys.stdin:
            name, reps = line.split()
            print(json.dumps({"ms": timed(work[name], int(reps), 1)}), flush=True)
        return
    print(json.dumps({
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "sac_update_ms": timed(work["sac_update"], args.reps, 3),
        "reward_step_ms": timed(work["reward_step"], max(2, args.reps // 2), 1),
        "relabel_100k_ms": timed(work["relabel_100k"], max(2, args.reps // 4), 1),
    }))


if __name__ == "__main__":
    main()
