#!/usr/bin/env python3
"""The PyTorch reference for benches/td3_update.rs (not part of the test suite).

One PER-TD3 training step with the Table 2/3 guidance networks (obs 11, action 1, 8 hidden
layers), batch 128, from a filled 100k-transition prioritized buffer: proportional sampling,
clipped double-Q target with target policy smoothing, IS-weighted MSE of both critics,
Adam (fused=True, weight decay 0), soft update of the critic targets every update, actor +
actor target every 10th update (and the actor-every-update figure), then the priority write.
Also the batch-1 actor forward. Prints medians over repetitions, the same figures as the
Rust bench.

    pip install torch numpy        # the default wheel (CUDA libraries included) runs on CPU
    python benches/td3_update_torch.py [--threads 1 2] [--reps 7]
"""

import argparse
import statistics
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

OBS, ACT, HID, BATCH, N = 11, 1, 8, 128, 100_000
GAMMA, TAU, LR, DELAY = 0.99, 0.01, 1e-3, 10
POLICY_NOISE, NOISE_CLIP, ALPHA, BETA = 0.2, 0.5, 0.5, 0.4


class Actor(nn.Module):
    """Table 3: input 64 tanh, 8 x 256 tanh, tanh output."""

    def __init__(self):
        super().__init__()
        dims = [OBS, 64] + [256] * HID + [ACT]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))

    def forward(self, x):
        for layer in self.layers:
            x = torch.tanh(layer(x))
        return x


class Critic(nn.Module):
    """Table 2: state and action input layers of 128 ReLU, concatenated, 8 x 256 ReLU, linear."""

    def __init__(self):
        super().__init__()
        self.s = nn.Linear(OBS, 128)
        self.a = nn.Linear(ACT, 128)
        dims = [256] + [256] * HID
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        self.out = nn.Linear(256, 1)

    def forward(self, s, a):
        h = torch.cat([F.relu(self.s(s)), F.relu(self.a(a))], dim=1)
        for layer in self.hidden:
            h = F.relu(layer(h))
        return self.out(h)


class Td3:
    def __init__(self, delay):
        torch.manual_seed(1)
        self.delay = delay
        self.actor, self.qf1, self.qf2 = Actor(), Critic(), Critic()
        self.actor_t, self.qf1_t, self.qf2_t = Actor(), Critic(), Critic()
        for t, o in [(self.actor_t, self.actor), (self.qf1_t, self.qf1), (self.qf2_t, self.qf2)]:
            t.load_state_dict(o.state_dict())
        self.q_opt = torch.optim.Adam(
            list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=LR, fused=True
        )
        self.a_opt = torch.optim.Adam(self.actor.parameters(), lr=LR, fused=True)
        self.updates = 0

    @staticmethod
    def soft_update(target, online):
        with torch.no_grad():
            tp, op = list(target.parameters()), list(online.parameters())
            torch._foreach_lerp_(tp, op, TAU)

    def update(self, s, a, r, s2, term, w):
        with torch.no_grad():
            noise = (torch.randn_like(a) * POLICY_NOISE).clamp(-NOISE_CLIP, NOISE_CLIP)
            a2 = (self.actor_t(s2) + noise).clamp(-1.0, 1.0)
            q_next = torch.min(self.qf1_t(s2, a2), self.qf2_t(s2, a2)).view(-1)
            y = r + GAMMA * (1.0 - term) * q_next
        q1 = self.qf1(s, a).view(-1)
        q2 = self.qf2(s, a).view(-1)
        qf1_loss = (w * (q1 - y) ** 2).mean()
        qf2_loss = (w * (q2 - y) ** 2).mean()
        self.q_opt.zero_grad(set_to_none=True)
        (qf1_loss + qf2_loss).backward()
        self.q_opt.step()
        self.soft_update(self.qf1_t, self.qf1)
        self.soft_update(self.qf2_t, self.qf2)
        self.updates += 1
        if self.updates % self.delay == 0:
            actor_loss = -self.qf1(s, self.actor(s)).mean()
            self.a_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.a_opt.step()
            self.soft_update(self.actor_t, self.actor)
        return (y - torch.min(q1, q2)).abs().detach()


class Buffer:
    """Proportional PER over numpy arrays (stratified draws via cumulative sums)."""

    def __init__(self, rng):
        self.s = torch.from_numpy(rng.uniform(-1, 1, (N, OBS)).astype(np.float32))
        self.a = torch.from_numpy(rng.uniform(-1, 1, (N, ACT)).astype(np.float32))
        self.r = torch.from_numpy(rng.uniform(-0.01, 0.01, N).astype(np.float32))
        self.s2 = torch.from_numpy(rng.uniform(-1, 1, (N, OBS)).astype(np.float32))
        self.term = torch.from_numpy((np.arange(N) % 1000 == 999).astype(np.float32))
        self.p = np.ones(N)
        self.rng = rng

    def sample(self):
        cum = np.cumsum(self.p)
        total = cum[-1]
        u = (np.arange(BATCH) + self.rng.random(BATCH)) * total / BATCH
        idx = np.minimum(np.searchsorted(cum, u, side="right"), N - 1)
        w = (self.p.min() / self.p[idx]) ** BETA
        t = torch.from_numpy(idx)
        return idx, (self.s[t], self.a[t], self.r[t], self.s2[t], self.term[t],
                     torch.from_numpy(w.astype(np.float32)))

    def update(self, idx, td):
        self.p[idx] = (td.numpy().astype(np.float64) + 1e-6) ** ALPHA


def time_steps(td3, buf, per_rep, reps):
    def step():
        idx, batch = buf.sample()
        td = td3.update(*batch)
        buf.update(idx, td)

    for _ in range(per_rep):
        step()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(per_rep):
            step()
        out.append((time.perf_counter() - t) * 1e3 / per_rep)
    return statistics.median(out)


def time_actor(actor, reps, n=2000):
    x = torch.sin(torch.arange(OBS, dtype=torch.float32) * 0.37).view(1, OBS)
    with torch.no_grad():
        for _ in range(n):
            actor(x)
        out = []
        for _ in range(reps):
            t = time.perf_counter()
            for _ in range(n):
                actor(x)
            out.append((time.perf_counter() - t) * 1e6 / n)
    return statistics.median(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args()
    print(f"torch {torch.__version__}; guidance nets (obs {OBS}, action {ACT}, H = {HID}), "
          f"batch {BATCH}, PER buffer {N}; medians of {args.reps} repetitions")
    print("| threads | amortised ms/update (actor every 10th) | actor every update ms "
          "| actor fwd batch 1 µs |")
    print("|---|---|---|---|")
    for n in args.threads:
        torch.set_num_threads(n)
        buf = Buffer(np.random.default_rng(0))
        amortised = time_steps(Td3(DELAY), buf, 5 * DELAY, args.reps)
        every = time_steps(Td3(1), buf, 20, args.reps)
        act_us = time_actor(Td3(DELAY).actor, args.reps)
        print(f"| {n} | {amortised:.2f} | {every:.2f} | {act_us:.1f} |")


if __name__ == "__main__":
    main()
