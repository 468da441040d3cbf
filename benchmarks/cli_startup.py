"""Start-up time of the command line: ``deepmvs --help`` and ``deepmvs <command> --help``.

Usage: .venv/bin/python benchmarks/cli_startup.py [--repeats 7]
Prints the median wall seconds of each command (a fresh interpreter each time, as a user runs it) and
whether torch / numpy were imported on the way (they must not be: the issue bar is 0.5 s).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

COMMANDS = [[], ["depth"], ["sfm"], ["fuse"], ["eval"], ["train"], ["report"]]
PROBE = (
    "import sys\n"
    "from click.testing import CliRunner\n"
    "from deepmvs_cli.cli import cli\n"
    "CliRunner().invoke(cli, sys.argv[1:] + ['--help'])\n"
    "print(int('torch' in sys.modules), int('numpy' in sys.modules))\n"
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    exe = [sys.executable, "-m", "deepmvs_cli"]
    print("| command | median s | min s | imports torch | imports numpy |")
    print("|---|---|---|---|---|")
    for cmd in COMMANDS:
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            subprocess.run([*exe, *cmd, "--help"], check=True, stdout=subprocess.DEVNULL)
            times.append(time.perf_counter() - t0)
        probe = subprocess.run(
            [sys.executable, "-c", PROBE, *cmd], check=True, capture_output=True, text=True
        ).stdout.split()
        name = " ".join(["deepmvs", *cmd, "--help"])
        print(
            f"| `{name}` | {statistics.median(times):.3f} | {min(times):.3f} | "
            f"{'yes' if probe[0] == '1' else 'no'} | {'yes' if probe[1] == '1' else 'no'} |"
        )


if __name__ == "__main__":
    main()
