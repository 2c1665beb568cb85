"""Element-steps per second of LQEnv rollouts on the paper's system (issue 3's benchmark).

Three ways to produce the same data (x_t, u_t, r_t, log π(u_t|x_t) for t < T, policy u = −Kx + Lε):

- ``env.rollout``: ``LQEnv.rollout(T, GaussianLinearPolicy, break_when_any_done=False)`` under no_grad;
- ``step_tensors``: a loop over the environment's pure-tensor step and its draw_* methods;
- ``plain``: the reference, a plain torch loop written out below with no torch_lq code.

Prints a markdown table: element-steps/s (batch × steps / s, best of ``--repeats``, the three
taking turns so that a shared machine's load falls on all alike), µs per step, and the ratios
(env.rollout / step_tensors isolates TorchRL's cost: both run the same arithmetic).
Targets: env.rollout ≥ 0.8 × plain at batch 65536 and at most 150 µs/step of overhead at batch 1.

Usage: ``python benchmarks/bench_env.py [--threads 1] [--steps 25] [--repeats 15]``
"""
from __future__ import annotations

import argparse
import math
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torch_lq.envs import LQEnv
from torch_lq.modules import GaussianLinearPolicy
from torch_lq.system import LQSystem

BATCHES = (1, 1024, 65536)


def plain_loop(system: LQSystem, K: torch.Tensor, L: torch.Tensor, batch: int, steps: int,
               generator: torch.Generator) -> dict[str, torch.Tensor]:
    """The reference: the dynamics of docs/theory.md §1 and the Gaussian policy as a bare torch loop."""
    A, B, C, D, Q, R = system.A, system.B, system.C, system.D, system.Q, system.R
    m, n, p, q = A.shape[0], B.shape[1], C.shape[0], D.shape[0]
    C_flat, D_flat = C.reshape(p * m, m), D.reshape(q * m, n)
    X0_half = torch.linalg.cholesky(system.X0)
    log_norm = L.diagonal().log().sum() + 0.5 * n * math.log(2 * math.pi)
    opts = dict(generator=generator, dtype=A.dtype)
    x = torch.randn(batch, m, **opts) @ X0_half.mT
    eps = torch.randn(batch, n, **opts)
    xs, us, rs, lps = [], [], [], []
    for _ in range(steps):
        u = -x @ K.mT + eps @ L.mT
        log_prob = -0.5 * (eps * eps).sum(-1) - log_norm
        w = torch.randn(batch, p + q, **opts)
        reward = -((x @ Q) * x).sum(-1) - ((u @ R) * u).sum(-1)
        x_next = (x @ A.mT + u @ B.mT
                  + ((x @ C_flat.mT).view(batch, p, m) * w[:, :p, None]).sum(1)
                  + ((u @ D_flat.mT).view(batch, q, m) * w[:, p:, None]).sum(1))
        eps = torch.randn(batch, n, **opts)
        xs.append(x), us.append(u), rs.append(reward), lps.append(log_prob)
        x = x_next
    return dict(observation=torch.stack(xs, 1), action=torch.stack(us, 1), reward=torch.stack(rs, 1),
                log_prob=torch.stack(lps, 1))


def step_tensors_loop(env: LQEnv, K: torch.Tensor, L: torch.Tensor, steps: int) -> dict[str, torch.Tensor]:
    """The same rollout through LQEnv's pure-tensor API (draw_* and step_tensors)."""
    n = K.shape[0]
    log_norm = L.diagonal().log().sum() + 0.5 * n * math.log(2 * math.pi)
    x, eps = env.draw_initial_state(), env.draw_action_noise()
    xs, us, rs, lps = [], [], [], []
    for _ in range(steps):
        u = -x @ K.mT + eps @ L.mT
        log_prob = -0.5 * (eps * eps).sum(-1) - log_norm
        x_next, reward = env.step_tensors(x, u, env.draw_noise())
        eps = env.draw_action_noise()
        xs.append(x), us.append(u), rs.append(reward), lps.append(log_prob)
        x = x_next
    return dict(observation=torch.stack(xs, -2), action=torch.stack(us, -2), reward=torch.stack(rs, -2),
                log_prob=torch.stack(lps, -1))


def best_times(fns: dict, repeats: int) -> dict[str, float]:
    """Best wall time of each function; the functions take turns, so that a shared machine's
    load falls on all of them alike."""
    for fn in fns.values():                                # warm-up
        fn()
    best = {name: math.inf for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    parser.add_argument("--steps", type=int, default=25, help="rollout length T (default 25)")
    parser.add_argument("--repeats", type=int, default=15,
                        help="timed repetitions, best kept (default 15; five times as many for batch ≤ 1024)")
    parser.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    system = LQSystem.paper()
    K = torch.tensor([[0.02], [0.04], [0.06]], dtype=torch.float64)
    Sigma = 0.05 * torch.eye(3, dtype=torch.float64)
    L = torch.linalg.cholesky(Sigma)
    policy = GaussianLinearPolicy(K=K, Sigma=Sigma)
    T = args.steps

    print(f"paper system (m=1, n=3, p=1, q=3), float64, T={T} steps, best of {args.repeats} "
          f"({5 * args.repeats} for batch ≤ 1024), "
          f"torch.set_num_threads({args.threads}), torch {torch.__version__}\n")
    print("| batch | plain loop (steps·b/s) | step_tensors loop | env.rollout | step_tensors / plain "
          "| env.rollout / plain | env.rollout / step_tensors | plain µs/step | env.rollout µs/step "
          "| overhead µs/step |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for batch in args.batches:
        env = LQEnv(system, batch_size=(batch,), seed=0)
        generator = torch.Generator().manual_seed(0)

        def rollout():
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                env.rollout(T, policy, break_when_any_done=False)

        def tensors():
            with torch.no_grad():
                step_tensors_loop(env, K, L, T)

        best = best_times({"plain": lambda: plain_loop(system, K, L, batch, T, generator),
                           "tensors": tensors, "env": rollout}, args.repeats * (5 if batch <= 1024 else 1))
        t_plain, t_tensor, t_env = best["plain"], best["tensors"], best["env"]
        rate = lambda t: batch * T / t                                       # noqa: E731
        print(f"| {batch} | {rate(t_plain):.3g} | {rate(t_tensor):.3g} | {rate(t_env):.3g} "
              f"| {t_plain / t_tensor:.2f} | {t_plain / t_env:.2f} | {t_tensor / t_env:.2f} | {1e6 * t_plain / T:.0f} "
              f"| {1e6 * t_env / T:.0f} | {1e6 * (t_env - t_plain) / T:.0f} |")


if __name__ == "__main__":
    main()
