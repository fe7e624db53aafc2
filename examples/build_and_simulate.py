"""Build a Drake diagram from a scenario, change it, simulate it, draw it.

    python examples/build_and_simulate.py --out runs/example
"""
import argparse
import shutil
import subprocess
from pathlib import Path

from drake_mfc.diagram.builder import build_diagram, simulate
from drake_mfc.scenario import Scenario
from drake_mfc.diagram.systems import PotentialFieldAvoidance

ROOT = Path(__file__).resolve().parents[1]

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--out", default="runs/example")
p.add_argument("--agents", type=int, default=30)
args = p.parse_args()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# 1. a scenario file, 30 agents, collision avoidance on with c_rep = 0.01, 20 epochs
scn = Scenario.load(ROOT / "diagrams" / "formation.yaml").with_options(agents=args.agents, c_rep=0.01)
scn = scn.replace(steps=20)

# 2. one call: build the diagram and simulate an episode
r = simulate(scn, seed=0)
print(f"formation, policy {scn.policy}, N = {scn.agents}: return {r.episode_return:.3f}, "
      f"min distance {r.min_distance:.3f}, avoidance {'stable' if r.max_step_ratio <= scn.avoidance.stable_fraction else 'UNSTABLE'}")

# 3. build it yourself and swap the avoidance subsystem for a stronger field
stronger = PotentialFieldAvoidance(scn.agents, scn.space, scn.avoidance)
sd = build_diagram(scn, avoidance_system=stronger)
ctx = sd.diagram.CreateDefaultContext()
stronger.set_parameters(stronger.GetMyMutableContextFromRoot(ctx), c_rep=0.05)
r2 = sd.simulate(seed=0, context=ctx)
print(f"with c_rep = 0.05: return {r2.episode_return:.3f}, min distance {r2.min_distance:.3f}, largest Euler "
      f"step {r2.max_step:.3f} = {r2.max_step_ratio:.2f} x the neighbour distance "
      f"({'stable' if r2.max_step_ratio <= scn.avoidance.stable_fraction else 'UNSTABLE: use a speed limit'})")
print("systems:", ", ".join(sd.systems))

# 4. draw it (DOT always; SVG when Graphviz is installed)
dot = sd.graphviz()
(out / "formation.dot").write_text(dot)
if shutil.which("dot"):
    (out / "formation.svg").write_bytes(subprocess.run(["dot", "-Tsvg"], input=dot.encode(),
                                                       capture_output=True, check=True, timeout=120).stdout)
    print(f"wrote {out}/formation.dot and formation.svg")
else:
    print(f"wrote {out}/formation.dot (install Graphviz for the SVG: apt-get install graphviz)")
