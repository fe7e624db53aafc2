"""The README and every page of docs/ run as written (issue 22): each page's
``bash`` and ``python`` blocks are extracted from the file and run in order in a
scratch copy of the user-facing folders, with smaller budgets where the text's
would take long (BUDGET, the only change made to them); a ``yaml file=NAME``
block is written to NAME first. Every other ``drake-mfc`` command the pages show
(``text`` blocks and inline code without placeholders) is parsed by the command
line, so a renamed command or option fails here."""
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zygote
from conftest import free_udp_block

ROOT = Path(__file__).resolve().parents[2]
PAGES = ["README.md"] + sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))
#: where a page's blocks run, inside the scratch copy
CWD = {"docs/extending.md": "examples/draw_cover"}
#: the text's budgets -> the test's (regex, replacement); nothing else is changed
BUDGET = [
    (r"--steps (400000|1000000|2000000)\b", "--steps 20000"),
    (r"--episodes (10|20)\b", "--episodes 2"),
    (r"(drake-mfc evaluate (?:(?!--episodes)[^\n#])*?)(\s*(?:#[^\n]*)?)$", r"\1 --episodes 4\2"),
    (r"--limit\b(?!-)", "--limit --limit-agents 2000"),
    (r"agents: \[10, 100, 1000\]", "agents: [10, 20]"),
    (r"^episodes: 20$", "episodes: 2"),
    # docs/flight.md's hundred drones on seven emulated radios, flown at six on two (and a short plan)
    (r"drake-mfc fleet 100 --radios 7", "drake-mfc fleet 6 --radios 2"),
    (r"(drake-mfc plan --fleet runs/fleet100\.yaml [^\n]*?)--quiet", r"\1--epochs 4 --quiet"),
]
FENCE = re.compile(r"^```([\w-]*)([^\n]*)\n(.*?)^```", re.S | re.M)


def blocks(text: str) -> list[tuple[str, str, str]]:
    """(language, info after it, body) of every fenced block, in order."""
    return [(m.group(1), m.group(2).strip(), m.group(3)) for m in FENCE.finditer(text)]


def cut(body: str) -> str:
    for pat, rep in BUDGET:
        body = re.sub(pat, rep, body, flags=re.M)
    return body


def workspace(tmp_path: Path) -> Path:
    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(ROOT / "diagrams", work / "diagrams")
    shutil.copytree(ROOT / "flight", work / "flight", ignore=shutil.ignore_patterns("plans"))
    shutil.copytree(ROOT / "examples", work / "examples", ignore=shutil.ignore_patterns("runs", "__pycache__"))
    # the copy's drones on free ports of this test's own, so pages that fly run side by side (pytest-xdist);
    # the pages' commands are unchanged
    fleet = work / "flight" / "crazyflies.yaml"
    ports = [int(p) for p in re.findall(r"udp://127\.0\.0\.1:(\d+)", fleet.read_text())]
    base = free_udp_block(max(ports) - min(ports) + 1)
    fleet.write_text(re.sub(r"(udp://127\.0\.0\.1:)(\d+)", lambda m: f"{m.group(1)}{base + int(m.group(2)) - min(ports)}",
                            fleet.read_text()))
    return work


def runnable(page: str) -> list[int]:
    """The indices of a page's bash and python blocks."""
    return [k for k, (lang, _, _) in enumerate(blocks((ROOT / page).read_text())) if lang in ("bash", "python")]


def installed(tmp_path: Path) -> Path:
    """The package as a user installs it (issue 47): a wheel built from a copy of the sources
    (``pip install .``, not editable), installed into a folder of its own; its shipped fleet's
    drones on free ports of this test's own. Returns the folder (``bin/drake-mfc`` in it)."""
    src = tmp_path / "src"
    src.mkdir()
    for f in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(ROOT / f, src / f)
    junk = shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc", "plans", "*.egg-info")
    for d in ("drake_mfc", "diagrams", "flight"):
        shutil.copytree(ROOT / d, src / d, ignore=junk)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    for cmd in (lambda: ["wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "wheel"), str(src)],
                lambda: ["install", "--no-deps", "--target", str(tmp_path / "site"),
                         *map(str, (tmp_path / "wheel").glob("*.whl"))]):
        r = subprocess.run(pip + cmd(), capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"{cmd()}:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    site = tmp_path / "site"
    fleet = site / "drake_mfc" / "data" / "flight" / "crazyflies.yaml"
    assert fleet.is_file() and (site / "drake_mfc" / "data" / "diagrams" / "moving_gaussian_flight.yaml").is_file()
    ports = [int(p) for p in re.findall(r"udp://127\.0\.0\.1:(\d+)", fleet.read_text())]
    base = free_udp_block(max(ports) - min(ports) + 1)
    fleet.write_text(re.sub(r"(udp://127\.0\.0\.1:)(\d+)", lambda m: f"{m.group(1)}{base + int(m.group(2)) - min(ports)}",
                            fleet.read_text()))
    return site


def run_installed(body: str, tmp_path: Path, env: dict) -> None:
    """The README's main job as a new user runs it: the installed package (:func:`installed`),
    its console script, from an empty folder (``tmp_path/work``): nothing of the checkout in
    reach, the shipped scenario, arena, fleet and policy found in the package."""
    site = installed(tmp_path)
    env = {**env, "PYTHONPATH": str(site), "PATH": f"{site / 'bin'}{os.pathsep}{env['PATH']}"}
    work = tmp_path / "work"
    r = subprocess.run([sys.executable, "-c", "import drake_mfc; print(drake_mfc.__file__)"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and Path(r.stdout.strip()).is_relative_to(site), r.stdout + r.stderr
    assert sorted(work.iterdir()) == [], "the main job must start from an empty folder"
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", body], cwd=work, env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, f"README main job, installed, from an empty folder:\n{body}\n{r.stdout[-3000:]}\n" \
                              f"{r.stderr[-3000:]}"


def run_page(page: str, tmp_path: Path, only: int | None = None) -> list[str]:
    """Run the page's blocks in order (``only``: that block alone; every
    ``yaml file=`` block is still written) in a scratch workspace; the README's
    main job installed, in an empty folder (:func:`run_installed`)."""
    main_job = page == "README.md" and only is not None and "bash scripts/setup.sh" in blocks(
        (ROOT / page).read_text())[only][2]
    if main_job:
        work = tmp_path / "work"
        work.mkdir()
    else:
        work = workspace(tmp_path)
    cwd = work / CWD.get(page, ".")
    env = {**os.environ, "DRAKE_MFC_TOC_CACHE": str(tmp_path / "toc"), "DRAKE_MFC_SCORE_CACHE": str(tmp_path / "scores"),
           "MPLBACKEND": "Agg"}
    # the console script as the user has it, run with this interpreter (forked from the tests' server of
    # pre-imported interpreters, tests/zygote.py: the same command, without 3-4 s of imports each)
    shim = tmp_path / "bin"
    shim.mkdir()
    run_python = " ".join(shlex.quote(a) for a in zygote.command(["-m", "drake_mfc"]))
    (shim / "drake-mfc").write_text(f"#!/bin/sh\nexec {run_python} \"$@\"\n")
    (shim / "drake-mfc").chmod(0o755)
    env["PATH"] = f"{shim}{os.pathsep}{env['PATH']}"
    ran = []
    for k, (lang, info, body) in enumerate(blocks((ROOT / page).read_text())):
        body = cut(body)
        if only is not None and k != only and lang != "yaml":
            continue
        if lang == "yaml" and info.startswith("file="):
            (cwd / info[5:]).write_text(body)
        elif lang == "bash":
            if page == "README.md" and "bash scripts/setup.sh" in body:
                body = quick_start(body)
                run_installed(body, tmp_path, env)
                ran.append(body)
                continue
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", body], cwd=cwd, env=env, capture_output=True,
                               text=True, timeout=900)
            assert r.returncode == 0, f"{page} block {k}:\n{body}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
            ran.append(body)
        elif lang == "python":
            script = cwd / f"_doc_block_{k}.py"
            script.write_text(body)
            r = subprocess.run(zygote.command([script.name]), cwd=cwd, env=env, capture_output=True, text=True,
                               timeout=900)
            assert r.returncode == 0, f"{page} block {k}:\n{body}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
            ran.append(body)
    return ran


def quick_start(body: str) -> str:
    """The README's two set-up commands: the test command must be exactly what
    CI runs (it cannot run itself here); the main job runs, set-up done."""
    lines = [ln for ln in body.splitlines() if ln.strip() and not ln.startswith("#")]
    assert lines == [ln for ln in lines if ln.startswith("bash scripts/setup.sh && ")], lines
    ci = (ROOT / ".ci" / "run").read_text()
    assert "bash scripts/setup.sh && python3 -m pytest" in ci and lines[1] == "bash scripts/setup.sh && python3 -m pytest"
    return lines[0].removeprefix("bash scripts/setup.sh && ")


#: pages whose blocks do not build on each other: each block is a test of its own, so they run side by
#: side; a block there that needs an earlier one fails on its own
BLOCKWISE = ("README.md",)
#: what a page's blocks must leave behind (path in the workspace, a text its block holds)
LEAVES = {"README.md": [("flight/plans/moving_gaussian_flight.flown.mcap",            # the main job flew
                         "upload flight/plans/moving_gaussian_flight.mcap --emulate --start"),
                        ("runs/agg/policy.safetensors", "--out runs/agg\n")],
          "docs/extending.md": [("examples/draw_cover/runs/coverage/policy.safetensors", "--out runs/coverage\n"),
                                ("examples/draw_cover/runs/coverage.mcap", "--out runs/coverage.mcap")]}
#: CPU seconds measured in the parallel suite (DRAKE_MFC_TEST_CPU; the longest start first)
PAGE_SECONDS = {"README.md": 290, "docs/flight.md": 90, "docs/extending.md": 45, "docs/usage.md": 75,
                "docs/studies.md": 50, "docs/training.md": 40}
CASES = [pytest.param(p, None, id=p, marks=pytest.mark.long(PAGE_SECONDS.get(p, 2))) for p in PAGES
         if p not in BLOCKWISE]
CASES += [pytest.param(p, k, id=f"{p}#{k}", marks=pytest.mark.long(120 if k == runnable(p)[0] else 60))
          for p in BLOCKWISE for k in runnable(p)]


@pytest.mark.parametrize("page,block", CASES)
def test_page_runs_as_written(page, block, tmp_path):
    ran = run_page(page, tmp_path, block)
    if page in ("README.md", "docs/usage.md", "docs/training.md", "docs/flight.md", "docs/studies.md",
                "docs/extending.md"):
        assert ran, f"{page} has no runnable block"
    work = tmp_path / "work"
    for path, made_by in LEAVES.get(page, []):
        if any(made_by in cut(body) + "\n" for body in ran):
            assert (work / path).is_file(), f"{page}: no {path}"


def test_every_block_of_a_blockwise_page_is_run_and_each_leaves_what_it_should():
    """Splitting a page into its blocks runs every block once, and every file a
    page must leave is made by exactly one of its blocks (else its check would
    never run)."""
    for page in BLOCKWISE:
        assert [c.values[1] for c in CASES if c.values[0] == page] == runnable(page) and len(runnable(page)) >= 4
    for page, leaves in LEAVES.items():
        bodies = [cut(blocks((ROOT / page).read_text())[k][2]) + "\n" for k in runnable(page)]
        for path, made_by in leaves:
            assert sum(made_by in b for b in bodies) == 1, (page, path)


def shown_commands(text: str) -> list[tuple[str, bool]]:
    """(command, complete) for every drake-mfc command a page shows but does not
    run: the lines of ``text`` blocks (complete commands, unless a synopsis with
    placeholders in [ ], | or ...) and inline code (a command, maybe with some options)."""
    found = []
    for lang, _, body in blocks(text):
        if lang == "text":
            found += [(ln.strip(), not re.search(r"[\[|]|\.\.\.", ln)) for ln in body.splitlines()
                      if ln.strip().startswith("drake-mfc ")]
    prose = FENCE.sub("", text)
    found += [(" ".join(m.group(1).split()), False) for m in re.finditer(r"`(drake-mfc [^`]+)`", prose)]
    return found


@pytest.mark.parametrize("page", PAGES)
def test_every_command_shown_exists(page, capsys):
    """Each shown command names a real subcommand and only its real options; a
    complete one parses."""
    from drake_mfc.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for cmd, complete in shown_commands((ROOT / page).read_text()):
        argv = shlex.split(cmd.replace("[", " ").replace("]", " ").replace("|", " "), comments=True)[1:]
        if argv[0].startswith("--"):
            assert argv[0] in ("--help", "--version"), f"{page}: `{cmd}`"
            continue
        assert argv[0] in sub.choices, f"{page}: `{cmd}`: no command {argv[0]!r}"
        known = set(sub.choices[argv[0]]._option_string_actions)
        bad = [a.split("=")[0] for a in argv[1:] if a.startswith("-") and a.split("=")[0] not in known
               and not re.fullmatch(r"-?[0-9.e-]+", a)]
        assert not bad, f"{page}: `{cmd}`: {argv[0]} has no option {bad}"
        if complete:
            try:
                parser.parse_args(argv)
            except SystemExit:
                pytest.fail(f"{page}: `{cmd}` does not parse: {capsys.readouterr().err.strip()}")


def test_the_budget_cut_changes_only_budgets():
    text = "drake-mfc evaluate diagrams/a.yaml --out r   # note\ndrake-mfc evaluate x.yaml --episodes 7\n"
    assert cut(text) == ("drake-mfc evaluate diagrams/a.yaml --out r --episodes 4   # note\n"
                         "drake-mfc evaluate x.yaml --episodes 7\n")
    assert cut("drake-mfc train s.yaml --steps 2000000 --out r") == "drake-mfc train s.yaml --steps 20000 --out r"
    assert shown_commands("`drake-mfc check p.mcap`\n```text\ndrake-mfc plan [S]\ndrake-mfc plan s.yaml\n```\n") == [
        ("drake-mfc plan [S]", False), ("drake-mfc plan s.yaml", True), ("drake-mfc check p.mcap", False)]


@pytest.mark.long(18)
def test_a_task_in_a_file_outside_the_repository_trains_evaluates_and_plans(tmp_path):
    """The example's task and controller files copied anywhere: the scenario and
    --policy find them by path; the policy trains and evaluates, the controller plans."""
    shutil.copy(ROOT / "examples" / "draw_cover" / "cover_task.py", tmp_path / "mytask.py")
    shutil.copy(ROOT / "examples" / "draw_cover" / "cover_ring.py", tmp_path / "myrule.py")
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
    r = subprocess.run(cmd + ["plan", "s.yaml", "--arena", str(ROOT / "flight" / "arena.yaml"), "--fleet",
                              str(ROOT / "flight" / "crazyflies.yaml"), "--policy", "myrule.py:TowardsRing",
                              "--epochs", "4", "--no-check", "--out", "p.mcap", "--quiet"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "p.mcap").is_file() and "every check" not in r.stderr


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


@pytest.mark.parametrize("page", PAGES + ["RESULTS.md", "benchmarks/README.md"])
def test_every_link_of_a_page_leads_somewhere(page):
    """Relative links name files that exist and, into a Markdown page, a heading it has."""
    src = ROOT / page
    bad = []
    for m in re.finditer(r"\]\(([^)\s]+)\)", src.read_text()):
        target = m.group(1)
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (src.parent / path).resolve() if path else src
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md":
            heads = {slug(h) for h in re.findall(r"^#+ (.*)$", dest.read_text(), re.M)}
            if anchor not in heads:
                bad.append(target)
    assert not bad, f"{page}: links to nothing: {bad}"
