#!/usr/bin/env bash
# Applies each known wrong-model mutation to a copy of the working tree's file, runs the
# test meant to catch it, restores the file, and says whether the suite caught it.
# Usage: bash scripts/check_mutations.sh    (about 30 s; exits 1 if any mutation survives)
set -uo pipefail
cd "$(dirname "$0")/.."
survived=0
mutate() {   # file old new pytest-args...
    local f=$1 old=$2 new=$3; shift 3
    cp "$f" "$f.mutbak"
    python3 - "$f" "$old" "$new" <<'PY' || { mv "$f.mutbak" "$f"; echo "cannot apply to $f"; survived=1; return; }
import sys
f, old, new = sys.argv[1:4]
s = open(f).read()
assert old in s, f"mutation target not found in {f}"
open(f, "w").write(s.replace(old, new, 1))
PY
    if python3 -m pytest -q -x -p no:cacheprovider "$@" >/dev/null 2>&1; then
        echo "SURVIVED: $f: $new"; survived=1
    else
        echo "caught:   $f: ${new:0:70}"
    fi
    mv "$f.mutbak" "$f"
}
P=tests/test_model_pins.py
mutate drake_mfc/_kernels.py "sd[m, k] = math.sqrt(variances[bm, m, k])" "sd[m, k] = variances[bm, m, k]" $P -k variances_are
mutate drake_mfc/rules.py "means + torch.sqrt(variances) * z" "means + variances * z" $P -k variances_are
mutate drake_mfc/tasks/moving_gaussian.py "math.sqrt(self.variance) * z" "self.variance * z" $P -k moving
mutate drake_mfc/tasks/task_allocation.py '        tasks = state["tasks"]
        record' '        tasks = self._arrivals(state["tasks"], state["tasks"][..., 3] > 0, t, seeds, space)
        record' $P -k before_arrivals
mutate drake_mfc/_kernels.py "pos[b, i, k] = lo[k] if x < lo[k] else (hi[k] if x > hi[k] else x)" "pos[b, i, k] = x" $P -k clips
mutate drake_mfc/avoidance.py "return space.clip(positions + av.h * vel)" "return positions + av.h * vel" $P -k clips
mutate drake_mfc/learn/ppo.py "            nv = self.value(self._flat(nxt))" "            nv = self.value(self._flat(nxt)) * (0.0 if done else 1.0)" $P -k bootstraps
mutate drake_mfc/learn/ppo.py "per = r.repeat_interleave(self.env.agents) if marl else r" "per = (r.repeat_interleave(self.env.agents) * torch.linspace(0.5, 1.5, r.numel() * self.env.agents)) if marl else r" $P -k common
mutate drake_mfc/tasks/formation.py "return means[comp] + math.sqrt(self.variance) * z" "return means[comp] + self.variance * z" $P -k formation_mixture
exit $survived
