"""``drake-mfc info``: a policy file's header."""
from __future__ import annotations



def register(sub) -> None:
    inf = sub.add_parser("info", help="print a policy file's header (task, sizes, training command)",
                         description="Print the JSON header of a policy file (or a shipped policy policies/<task>) "
                                     "without loading anything but tensors and JSON.")
    inf.add_argument("policy", metavar="POLICY", help="policy.safetensors or a shipped name, e.g. policies/formation")
    inf.add_argument("--json", action="store_true", help="print the header as JSON")
    inf.set_defaults(func=run)


def run(args) -> int:
    import json

    from ..learn.policy import load_policy_named

    pol = load_policy_named(args.policy)
    h = dict(pol.header)
    if args.json:
        print(json.dumps({"path": pol.path, **h}, indent=2, default=str))
        return 0
    print(f"{pol.path}")
    order = ("format", "version", "mode", "task", "network", "obs_dim", "act_dim", "hidden", "activation",
             "obs_scale", "slots", "space", "agents", "scenario", "seed", "steps", "command")
    for k in [k for k in order if k in h] + sorted(set(h) - set(order)):
        print(f"  {k}: {h[k]}")
    return 0
