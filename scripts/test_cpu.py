"""Sum what ``DRAKE_MFC_TEST_CPU=FILE python3 -m pytest`` recorded: the suite's CPU
seconds in all, and the tests that take the most, by CPU and by wall time.

    DRAKE_MFC_TEST_CPU=/tmp/cpu.tsv python3 -m pytest; python3 scripts/test_cpu.py /tmp/cpu.tsv
"""
import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", help="the FILE of DRAKE_MFC_TEST_CPU")
    ap.add_argument("--top", type=int, default=25, help="how many tests to list (default 25)")
    a = ap.parse_args(argv)
    rows = []
    for line in open(a.file):
        wall, cpu, node = line.rstrip("\n").split("\t", 2)
        rows.append((float(wall), float(cpu), node))
    if not rows:
        sys.exit(f"{a.file}: no tests recorded")
    print(f"{len(rows)} tests: {sum(r[0] for r in rows):.0f} s of test wall time, {sum(r[1] for r in rows):.0f} CPU s")
    print(f"\n{'cpu s':>7} {'wall s':>7}  test (by CPU)")
    for wall, cpu, node in sorted(rows, key=lambda r: -r[1])[:a.top]:
        print(f"{cpu:7.1f} {wall:7.1f}  {node}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
