"""How well a run's learned reward matches the simulator's.

usage: .venv/bin/python deploy/diag_reward.py runs/<name>

Reads the learner's checkpoint (checkpoints/latest: replay buffer and reward
ensemble, safetensors) and the oracle gateway's ground truth
(oracle-gt/gt-steps-0.bin), recomputes the ensemble-mean reward of every
stored (s, a) with numpy, and prints its correlation with the ground-truth
reward, the check that it equals the relabelled rewards stored in the replay
buffer, how often it ranks random 50-step segment pairs of one episode
the way the ground truth does, and the spread of either reward per step
(standard deviation and percentiles over the buffer). Then the gripper:
drawer-close's reward is zero unless the gripper action (the last action
dimension) is positive or the drawer is shut, so it prints per quarter of
the buffer how often the stored (sampled) actions and the deterministic
policy tanh(mu) on the same states close the gripper, and the true and
learned reward on either side (drawer-close-v3 runs only). Needs only
numpy (safetensors files are read by `decisions.tensors`).
"""
import numpy as np, sys, tomllib
from decisions import learned_reward, mlp, reward_members, tensors as load
run = sys.argv[1]
buf = load(f'{run}/checkpoints/latest/buffers.safetensors')
x = np.concatenate([buf['obs'], buf['actions']], 1)
seq = buf['seq']
# The gateway's ground truth: 12-byte records (little-endian u64 step, f32
# reward) per step it saw, in oracle-gt/gt-steps-0.bin.
rec = np.fromfile(f'{run}/oracle-gt/gt-steps-0.bin', dtype=np.dtype([('step', '<u8'), ('reward', '<f4')]))
truth = np.full(int(max(rec['step'].max(), seq.max())) + 1, np.nan, dtype=np.float32)
truth[rec['step']] = rec['reward']
gt = truth[seq]
if np.isnan(gt).any():
    sys.exit(f'{run}: {int(np.isnan(gt).sum())} replay steps have no ground truth in oracle-gt/gt-steps-0.bin')
r = learned_reward(reward_members(run), x)
def rank(a): return np.argsort(np.argsort(a))
def r3(v): return round(float(v), 3)
print('rows', len(r), 'pearson', np.corrcoef(r, gt)[0,1], 'spearman', np.corrcoef(rank(r), rank(gt))[0,1])
print('stored reward vs recomputed max diff', np.abs(buf['rewards'] - r).max())
# segment-level agreement on random 50-step segment pairs
rng = np.random.default_rng(0); ep = buf['episode']; agree = 0; n = 0
for _ in range(2000):
    a, b = rng.integers(0, len(r)-50, 2)
    if ep[a] != ep[a+49] or ep[b] != ep[b+49]: continue
    ga, gb = gt[a:a+50].sum(), gt[b:b+50].sum(); ra, rb = r[a:a+50].sum(), r[b:b+50].sum()
    if ga == gb: continue
    n += 1; agree += (ga > gb) == (ra > rb)
print('segment-pair agreement with GT', agree / n, 'of', n)
print('gt mean by quarter of buffer', [r3(q.mean()) for q in np.array_split(gt, 4)])
pct = [1, 25, 50, 75, 99]
print('per-step reward: std learned', r3(r.std()), 'true', r3(gt.std()),
      '| percentiles', pct, 'learned', [r3(v) for v in np.percentile(r, pct)], 'true', [r3(v) for v in np.percentile(gt, pct)])

# The gripper. Meta-World's drawer-close reward is the Hamacher product of
# reaching (itself Hamacher-multiplied by max(0, min(a[-1], 1))) and the
# drawer's place, or 10 at every step whose info['success'] is 1: a policy
# whose gripper action is never positive earns 0 until it shuts the drawer.
with open(f'{run}/config.toml', 'rb') as f:
    task = tomllib.load(f)['env']['task']
if task != 'drawer-close-v3':
    sys.exit(0)
# The actor's output is [mu, raw log-std]; mu's last column is the gripper's.
mu = mlp(load(f'{run}/checkpoints/latest/actor.safetensors'), buf['obs'], lambda h: np.maximum(h, 0), lambda h: h)
mean_grip = np.tanh(mu[:, buf['actions'].shape[1] - 1])
grip = buf['actions'][:, -1]
shut = gt >= 10 - 1e-4  # info['success'] is 1: the reward is 10 whatever the gripper
print('quarter: drawer shut | stored a[-1] > 0 | tanh(mu)[-1] > 0 (final policy) | drawer open: true reward a[-1] > 0 / <= 0 | learned a[-1] > 0 / <= 0')
def mean(v, sel): return r3(v[sel].mean()) if sel.any() else float('nan')
for q in np.array_split(np.arange(len(r)), 4):
    g, m, o = grip[q] > 0, mean_grip[q] > 0, ~shut[q]
    print(' ', r3(shut[q].mean()), '|', r3(g.mean()), '|', r3(m.mean()),
          '|', mean(gt[q], g & o), '/', mean(gt[q], ~g & o), '|', mean(r[q], g & o), '/', mean(r[q], ~g & o))
