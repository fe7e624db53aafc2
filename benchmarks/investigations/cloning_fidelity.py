"""How well the policy network can imitate a scenario's rules controller, offline:
episodes of the rules (plus N(0, noise^2) exploration) give (observation, raw
rules) pairs, a fresh policy network is fitted to them (Adam, cosine learning
rate, minibatch 256), optionally with DAgger rounds, and the clone is scored
against zero / oracle / rules on validation seeds 1000.. (not the report's 0..99).

    python benchmarks/investigations/cloning_fidelity.py diagrams/task_allocation.yaml --episodes 3000 \
        --epochs 20 --hidden 512,512 --mass-weight [--obs-scale 8] [--rounds 1] [--eval 20]
    python benchmarks/investigations/cloning_fidelity.py diagrams/task_allocation_slots.yaml --network binwise \
        --episodes 300 --epochs 20 --hidden 128,128 --mass-weight

Prints the training / held-out MSE per round and the scores. The task-allocation
attempts of RESULTS.md ("Shipped policies and training speed") are runs of it.
``--mass-weight`` counts only the bins that hold agents (``--init-occupied-only``).
"""
import argparse
import math
import tempfile
import time
from pathlib import Path

import torch

from drake_mfc.env.evaluate import evaluate
from drake_mfc.learn.config import PPOConfig
from drake_mfc.learn.networks import DTYPE
from drake_mfc.learn.policy import save_policy, space_header
from drake_mfc.learn.ppo import Trainer
from drake_mfc.scenario import Scenario

p = argparse.ArgumentParser()
p.add_argument("scenario"); p.add_argument("--episodes", type=int, default=200)
p.add_argument("--rounds", type=int, default=0); p.add_argument("--hidden", default="256,256")
p.add_argument("--network", default="mlp", help="mlp or binwise (task_allocation_slots)")
p.add_argument("--epochs", type=int, default=60); p.add_argument("--noise", type=float, default=0.1)
p.add_argument("--obs-scale", type=float, default=1.0); p.add_argument("--eval", type=int, default=20)
p.add_argument("--lr", type=float, default=1e-3); p.add_argument("--train-samples", type=int, default=None); p.add_argument("--mass-weight", action="store_true")
a = p.parse_args()
torch.set_num_threads(1)
scn = Scenario.load(a.scenario).with_options(avoidance=False)
hidden = tuple(int(h) for h in a.hidden.split(","))
cfg = PPOConfig(init="rules", hidden=hidden, obs_scale=a.obs_scale, steps=10**7, target_samples=a.train_samples,
                network=a.network)
tr = Trainer(scn, cfg)
ctl = tr._rules()
net = tr.policy

def collect(actor_net, episodes):
    X, Y = [], []
    done_eps = 0
    while done_eps < episodes:
        o = tr._new_episodes(); done = False
        while not done:
            lab = tr._clone_labels(ctl.rules_of(o))
            if actor_net is None: act = lab
            else:
                with torch.no_grad(): act = actor_net(o.to(DTYPE))[0].to(torch.float64)
            X.append(o.to(DTYPE)); Y.append(lab.to(DTYPE))
            o, _, done, _ = tr.view.step(act + a.noise * torch.randn(lab.shape, generator=tr.gen, dtype=torch.float64))
        done_eps += tr.env.batch_size
    return torch.cat(X), torch.cat(Y)

def fit(X, Y, epochs):
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    n = X.shape[0]; steps = epochs * math.ceil(n / 256); k = 0
    for ep in range(epochs):
        perm = torch.randperm(n, generator=tr.gen); tot = 0
        for s in range(0, n, 256):
            idx = perm[s:s + 256]
            for g in opt.param_groups: g["lr"] = a.lr * 0.5 * (1 + math.cos(math.pi * k / steps))
            k += 1
            err = (net(X[idx])[0] - Y[idx]) ** 2
            if a.mass_weight:
                Mb = tr.env.space.num_bins
                wgt = (X[idx][:, :Mb] > 0).to(err.dtype).repeat_interleave(err.shape[1] // Mb, dim=1)
                loss = (err * wgt).sum() / wgt.sum().clamp(min=1)
            else:
                loss = err.mean()
            opt.zero_grad(); loss.backward(); opt.step(); tot += float(loss.detach()) * len(idx) / n
    return tot

def test_mse(X, Y):
    with torch.no_grad(): return float(((net(X)[0] - Y) ** 2).mean())

def score(policy, episodes):
    """Mean return of ``policy`` over seeds 1000.. (the evaluator every command uses)."""
    return evaluate(scn.replace(policy=policy, seed=1000), episodes=episodes, progress=False).returns.mean()

t0 = time.time()
X, Y = collect(None, a.episodes)
Xt, Yt = collect(None, 40)   # held-out rules data
print(f"data {X.shape[0]} in {time.time()-t0:.0f}s", flush=True)
for rnd in range(a.rounds + 1):
    if rnd > 0:
        X2, Y2 = collect(net, a.episodes); X, Y = torch.cat((X, X2)), torch.cat((Y, Y2))
    t1 = time.time(); tl = fit(X, Y, a.epochs)
    print(f"round {rnd}: n={X.shape[0]} train {tl:.5f} test(rules states) {test_mse(Xt, Yt):.5f} fit {time.time()-t1:.0f}s", flush=True)
z, o, r = (score(p, a.eval) for p in ("zero", "oracle", "rules"))
with tempfile.TemporaryDirectory() as d:
    save_policy(Path(d) / "clone.safetensors", net, {"mode": "mfc", "task": scn.task, "space": space_header(scn.space),
                                                     "agents": scn.agents, "scenario": scn.name, "command": "", "seed": 0})
    c = score(str(Path(d) / "clone.safetensors"), a.eval)
sc = lambda j: (j - z) / (o - z)
print(f"zero {z:.2f} oracle {o:.2f} rules {r:.2f} ({sc(r):.3f}) clone {c:.2f} ({sc(c):.3f}) total {time.time()-t0:.0f}s", flush=True)
