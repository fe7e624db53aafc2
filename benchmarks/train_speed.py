"""Where a PPO train batch's time goes, measured in one run (the machine is
shared and noisy: compare within a run).

    python benchmarks/train_speed.py [--batches 5] [--agents 300 3000 30000]

Prints, for aggregation at Table I's batch (4000 steps, minibatch 1000, 5
passes, 2 x 256 tanh):

- the batch split into the rollout's environment steps, its network forward
  passes, the rest of the rollout (sampling, GAE, bookkeeping), the update, and
  beside the update a plain torch loop of the same update (the same networks,
  minibatches, clipped surrogate, KL term and clamped value loss, Adam), and
  that loop under bfloat16 autocast;
- the binwise network's batch time against the mlp's on task_allocation_slots,
  and where each one's update spends it (matrix products, tanh and its
  gradient, the rest; torch's profiler, self time of one update), beside what
  one float32 tanh costs against a sigmoid on the binwise hidden layer's shape;
- the cloning warm start of the default preset against PPO's steps/s;
- what a checkpoint of ``drake-mfc train`` costs (progress.csv, policy,
  checkpoint, the curve.png redraw);
- the whole loop's steps/s at N = 300, 3000 and 30000 agents.

Every figure is the median over ``--batches`` batches after one warm-up batch.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from drake_mfc.learn import PPOConfig, Trainer
from drake_mfc.learn.config import preset_key, preset_settings
from drake_mfc.learn.run import CURVE_EVERY_S
from drake_mfc.learn.networks import kl_divergence, log_prob
from drake_mfc.scenario import Scenario


class Timer:
    """Wraps a callable and sums its wall-clock time."""

    def __init__(self, fn):
        self.fn, self.total = fn, 0.0

    def __call__(self, *a, **k):
        t = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.total += time.perf_counter() - t


def split_batch(tr: Trainer, batches: int) -> dict[str, float]:
    env_t, pol_t, val_t = Timer(tr.view.step), Timer(tr.policy.forward), Timer(tr.value.forward)
    tr.view.step, tr.policy.forward, tr.value.forward = env_t, pol_t, val_t
    parts: dict[str, list[float]] = {k: [] for k in ("environment", "forward passes", "rest of rollout", "update",
                                                     "batch")}
    tr.train_batch()                                        # warm-up
    for _ in range(batches):
        env_t.total = pol_t.total = val_t.total = 0.0
        t0 = time.perf_counter()
        batch, _ = tr.rollout()
        t1 = time.perf_counter()
        fwd = pol_t.total + val_t.total                     # the rollout's passes (update timed apart)
        env = env_t.total
        tr.update(batch)
        t2 = time.perf_counter()
        parts["environment"].append(env)
        parts["forward passes"].append(fwd)
        parts["rest of rollout"].append(t1 - t0 - env - fwd)
        parts["update"].append(t2 - t1)
        parts["batch"].append(t2 - t0)
    del tr.view.step, tr.policy.forward, tr.value.forward   # back to the class methods
    return {k: statistics.median(v) for k, v in parts.items()}


def plain_update(tr: Trainer, batch: dict, bf16: bool) -> float:
    """The same update as a plain torch loop (no statistics, no bookkeeping)."""
    cfg = tr.config
    params = list(tr.policy.parameters()) + list(tr.value.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr, fused=True)
    n = batch["obs"].shape[0]
    A = tr.view.act_dim
    t0 = time.perf_counter()
    for _ in range(cfg.sgd_iters):
        perm = torch.randperm(n)
        for s in range(0, n - cfg.minibatch + 1, cfg.minibatch):
            i = perm[s:s + cfg.minibatch]
            o = batch["obs"][i]
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = tr.policy.net(o)
                v = tr.value(o)
            out, v = out.float(), v.float()
            mean, ls = out[:, :A], out[:, A:]
            ratio = torch.exp(log_prob(mean, ls, batch["actions"][i]) - batch["logp"][i])
            adv = batch["adv"][i]
            loss = (-torch.minimum(adv * ratio, adv * ratio.clamp(1 - cfg.clip, 1 + cfg.clip))
                    + tr.kl_coeff * kl_divergence(batch["mean"][i], batch["log_std"][i], mean, ls)
                    + torch.clamp((v - batch["targets"][i]) ** 2, 0, cfg.vf_clip)).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return time.perf_counter() - t0


#: the profiler's names for the update's matrix products and its tanh (forward, gradient)
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")
TANH_OPS = ("aten::tanh", "aten::tanh_backward")


def update_shares(tr: Trainer) -> dict[str, float]:
    """Seconds of self time in one update (after a warm-up update on the same
    batch), summed into matrix products, tanh forward, tanh gradient and the rest."""
    from torch.profiler import ProfilerActivity, profile

    batch, _ = tr.rollout()
    tr.update(batch)                                        # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        tr.update(batch)
    out = {"matrix products": 0.0, "tanh": 0.0, "tanh gradient": 0.0, "rest": 0.0}
    for ev in prof.key_averages():
        s = ev.self_cpu_time_total / 1e6
        key = ("matrix products" if ev.key in MATMUL_OPS else "tanh" if ev.key == TANH_OPS[0]
               else "tanh gradient" if ev.key == TANH_OPS[1] else "rest")
        out[key] += s
    return out


def element_ns(fn, x: torch.Tensor, repeats: int = 10) -> float:
    """Median nanoseconds per element of ``fn(x)``."""
    fn(x)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn(x)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) / x.numel() * 1e9


def median_update(tr: Trainer, batches: int, bf16: bool) -> float:
    batch, _ = tr.rollout()
    plain_update(tr, batch, bf16)                           # warm-up
    return statistics.median(plain_update(tr, batch, bf16) for _ in range(batches))


def loop_speed(scn: Scenario, cfg: PPOConfig, batches: int) -> float:
    tr = Trainer(scn, cfg)
    tr.train_batch()
    t0, s0 = time.perf_counter(), tr.steps
    for _ in range(batches):
        tr.train_batch()
    return (tr.steps - s0) / (time.perf_counter() - t0)


def checkpoint_costs(tr: Trainer, repeats: int = 3) -> dict[str, float]:
    """Median seconds of what ``train`` writes at a checkpoint, for 250 rows of progress."""
    import tempfile
    from pathlib import Path

    from drake_mfc.learn.policy import save_policy
    from drake_mfc.learn.run import _save_checkpoint, _write_csv, draw_curve

    s = tr.train_batch()
    rows = [{**s.__dict__, "steps": 4000 * (i + 1), "score": 0.5, "elapsed_s": float(i)} for i in range(250)]
    out: dict[str, list[float]] = {"progress.csv": [], "policy.safetensors": [], "checkpoint.safetensors": [],
                                   "curve.png redraw": []}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for _ in range(repeats):
            for name, fn in (("progress.csv", lambda: _write_csv(d / "progress.csv", rows)),
                             ("policy.safetensors", lambda: save_policy(d / "policy.safetensors", tr.policy, {})),
                             ("checkpoint.safetensors", lambda: _save_checkpoint(d / "checkpoint.safetensors", tr)),
                             ("curve.png redraw", lambda: draw_curve(rows, "aggregation", d / "curve.png"))):
                t = time.perf_counter()
                fn()
                out[name].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in out.items()}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, default=5)
    p.add_argument("--agents", type=int, nargs="+", default=[300, 3000, 30000])
    a = p.parse_args()
    units = [n for n, f in (("AVX512-BF16", "_is_avx512_bf16_supported"), ("AMX", "_is_amx_tile_supported"))
             if getattr(torch.cpu, f, lambda: False)()]
    from readme_timings import machine   # benchmarks/ is the script's folder

    print(f"# PPO batch time ({machine()}; {torch.get_num_threads()} "
          f"torch threads, bfloat16 units: {', '.join(units) or 'none (autocast emulates bfloat16)'}; "
          f"median of {a.batches} batches after one warm-up)\n")
    agg = Scenario.load("diagrams/aggregation.yaml")
    cfg = PPOConfig(lr=3e-4)
    tr = Trainer(agg, cfg)
    parts = split_batch(tr, a.batches)
    plain = median_update(tr, a.batches, False)
    bf16 = median_update(tr, a.batches, True)
    print("## aggregation, 4000 steps per batch\n")
    print("| part | seconds |")
    print("|---|---|")
    for k, v in parts.items():
        print(f"| {k} | {v:.3f} |")
    print(f"| plain torch loop of the same update | {plain:.3f} |")
    print(f"| plain torch loop, bfloat16 autocast | {bf16:.3f} |")
    print(f"\nwhole loop: {4000 / parts['batch']:,.0f} steps/s\n", flush=True)

    print("## binwise against mlp (task_allocation_slots, 4000 steps per batch)\n")
    slots = Scenario.load("diagrams/task_allocation_slots.yaml")
    kw = {k: v for k, v in preset_settings("shipped", preset_key(slots)).items() if not k.startswith(("init", "bc"))}
    mlp = split_batch(Trainer(slots, PPOConfig(**{**kw, "network": "mlp", "hidden": (256, 256)})), a.batches)
    bw = split_batch(Trainer(slots, PPOConfig(**kw)), a.batches)
    print("| network | rollout forward | update | batch |")
    print("|---|---|---|---|")
    print(f"| mlp 2 x 256 | {mlp['forward passes']:.3f} | {mlp['update']:.3f} | {mlp['batch']:.3f} |")
    print(f"| binwise 2 x 128 (shipped) | {bw['forward passes']:.3f} | {bw['update']:.3f} | {bw['batch']:.3f} |")
    print(f"\nbinwise / mlp batch time: {bw['batch'] / mlp['batch']:.2f}x\n", flush=True)
    print("where one update's time goes (self time under torch's profiler, seconds; the profiler adds a little):\n")
    print("| network | matrix products | tanh | tanh gradient | rest | total |")
    print("|---|---|---|---|---|---|")
    for name, net in (("mlp 2 x 256", PPOConfig(**{**kw, "network": "mlp", "hidden": (256, 256)})),
                      ("binwise 2 x 128 (shipped)", PPOConfig(**kw))):
        sh = update_shares(Trainer(slots, net))
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in sh.values()) + f" | {sum(sh.values()):.3f} |")
    h = torch.randn(1000 * 36, 128)                         # a minibatch's binwise hidden layer
    tanh_ns, sig_ns = element_ns(torch.tanh, h), element_ns(torch.sigmoid, h)
    print(f"\nfloat32 tanh on [36000, 128]: {tanh_ns:.2f} ns per element, sigmoid {sig_ns:.2f} ns "
          f"({tanh_ns / sig_ns:.1f}x)\n", flush=True)

    print("## cloning warm start of the default preset (aggregation)\n")
    sh = PPOConfig(**preset_settings("shipped", "aggregation"))
    tr = Trainer(agg, sh)
    t0 = time.perf_counter()
    s0 = tr.behaviour_clone()
    clone = time.perf_counter() - t0
    ppo = loop_speed(agg, sh, a.batches)
    print(f"cloning: {s0.steps:,} steps of the rules in {clone:.1f} s; PPO: {ppo:,.0f} steps/s, so a default "
          f"1,000,000-step run spends {clone:.1f} s cloning and {(1e6 - s0.steps) / ppo:.0f} s in PPO "
          f"({100 * clone / (clone + (1e6 - s0.steps) / ppo):.0f}%)\n", flush=True)

    print("## what a checkpoint costs the run loop (aggregation, 250 rows of progress)\n")
    ck = checkpoint_costs(tr)
    print("| part | seconds |")
    print("|---|---|")
    for k, v in ck.items():
        print(f"| {k} | {v:.3f} |")
    print(f"\ncurve.png is redrawn at most every {CURVE_EVERY_S:.0f} s (at every 10-batch checkpoint it "
          f"cost {100 * ck['curve.png redraw'] / (parts['batch'] * 10):.0f}% of those 10 batches)\n", flush=True)

    print("## cost in N (aggregation, whole loop)\n")
    print("| agents | steps/s | relative to N = 300 |")
    print("|---|---|---|")
    base = None
    for n in a.agents:
        sp = loop_speed(agg.replace(agents=n), cfg, max(2, a.batches // 2))
        base = base or sp
        print(f"| {n:,} | {sp:,.0f} | {sp / base:.2f} |", flush=True)


if __name__ == "__main__":
    main()
