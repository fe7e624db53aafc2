"""docs/extending.md runs as written (issue 22): every bash and Python block is
extracted from the file and run in a copy of examples/draw_cover, with a smaller
training budget than the text's."""
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "extending.md"
#: the text's budgets -> the test's (the commands are otherwise run as written)
BUDGET = [(r"--steps 1000000", "--steps 8000"), (r"--episodes 10\b", "--episodes 2")]


def blocks(text: str) -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in re.finditer(r"```(bash|python)\n(.*?)```", text, re.S)]


def test_the_doc_has_the_walkthrough_blocks():
    kinds = [k for k, _ in blocks(DOC.read_text())]
    assert kinds.count("bash") >= 4 and kinds.count("python") >= 1


def test_docs_extending_runs_as_written(tmp_path):
    work = tmp_path / "examples" / "draw_cover"
    shutil.copytree(ROOT / "examples" / "draw_cover", work, ignore=shutil.ignore_patterns("runs", "__pycache__"))
    (tmp_path / "flight").mkdir()
    for f in ("arena.yaml", "crazyflies.yaml"):
        shutil.copy(ROOT / "flight" / f, tmp_path / "flight" / f)
    drake_mfc = [sys.executable, "-m", "drake_mfc"]
    for k, (kind, body) in enumerate(blocks(DOC.read_text())):
        if kind == "bash":
            for line in body.strip().splitlines():
                for pat, rep in BUDGET:
                    line = re.sub(pat, rep, line)
                args = line.split()
                assert args[0] == "drake-mfc", line
                r = subprocess.run(drake_mfc + args[1:], cwd=work, capture_output=True, text=True, timeout=600)
                assert r.returncode == 0, f"{line}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        else:
            script = work / f"_doc_block_{k}.py"
            script.write_text(body)
            r = subprocess.run([sys.executable, script.name], cwd=work, capture_output=True, text=True, timeout=600)
            assert r.returncode == 0, f"{body}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    assert (work / "runs" / "coverage" / "policy.safetensors").is_file()
    assert (work / "runs" / "coverage.mcap").is_file()


def test_a_task_in_a_file_outside_the_repository_trains_and_evaluates(tmp_path):
    """The example's task file copied anywhere: the scenario finds it by path."""
    shutil.copy(ROOT / "examples" / "draw_cover" / "cover_task.py", tmp_path / "mytask.py")
    (tmp_path / "s.yaml").write_text("task: mytask.py:Coverage\nagents: 50\nsteps: 5\npolicy: oracle\n")
    cmd = [sys.executable, "-m", "drake_mfc"]
    r = subprocess.run(cmd + ["train", "s.yaml", "--steps", "2000", "--train-batch", "1000", "--minibatch", "250",
                              "--eval-every", "1000", "--out", "run", "--quiet"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "score" in r.stdout
    r = subprocess.run(cmd + ["evaluate", "s.yaml", "--policy", "run/policy.safetensors", "--episodes", "2",
                              "--out", "ev"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    from drake_mfc.learn import load_policy
    assert load_policy(tmp_path / "run" / "policy.safetensors").header["task"] == "coverage"
