"""Thousands of seeded mutations of real and hand-built files through every reader of files we did
not write: each read gives the original contents, a well-formed file's contents (checked by an
independent reader) or the reader's named error; never a crash, a hang, another exception or
more than a fixed memory budget. The fuzzer runs in subprocesses (tests/fuzz_readers.py), so a
crash is caught and named by its case."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

CASES = {"torch": 2500, "instance_db": 600, "simbot_db": 1000, "safetensors": 1500}
TIMEOUT_S = 600  # a hang shows as a timeout; the whole run takes ~30 s on 2 cores
SLOWEST_CASE_S = 10.0  # a case is read in well under 0.1 s


def outcomes(lines: list[str]) -> tuple[list[dict], dict | None]:
    records = [json.loads(line) for line in lines if line.strip()]
    summary = next((r["summary"] for r in records if "summary" in r), None)
    return [r for r in records if "case" in r], summary


def test_every_reader_survives_mutated_files(tmp_path, fixtures_dir):
    kinds = {k: n for k, n in CASES.items() if k != "torch" or importlib.util.find_spec("torch")}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    workers = {}
    for kind, cases in kinds.items():
        (tmp_path / kind).mkdir()
        command = [sys.executable, str(REPO_ROOT / "tests/fuzz_readers.py"), kind, f"--cases={cases}",
                   f"--workdir={tmp_path / kind}", f"--fixtures={fixtures_dir}"]
        workers[kind] = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    report = {}
    for kind, worker in workers.items():
        stdout, stderr = worker.communicate(timeout=TIMEOUT_S)
        records, summary = outcomes(stdout.splitlines())
        last = records[-1] if records else None
        assert worker.returncode == 0 and summary, (
            f"{kind} fuzzer exited {worker.returncode} after case {last}: the next case crashed it\n{stderr[-3000:]}"
        )
        assert len(records) == kinds[kind]
        unexpected = [r for r in records if r["outcome"].startswith("UNEXPECTED")]
        assert not unexpected, f"{kind}: {len(unexpected)} unexpected outcomes, e.g. {unexpected[:3]}"
        counts = {o: sum(r["outcome"] == o for r in records) for o in ("original", "valid", "refused")}
        assert counts["refused"] > 0 and counts["original"] + counts["valid"] > 0, counts
        assert summary["peak_rss_growth_bytes"] <= summary["memory_budget_bytes"], summary
        assert summary["slowest_case_s"] < SLOWEST_CASE_S, summary
        report[kind] = {**counts, "slowest_case_s": round(summary["slowest_case_s"], 3),
                        "peak_rss_growth_MiB": summary["peak_rss_growth_bytes"] >> 20}
    print(json.dumps(report, indent=1))
    if "torch" not in kinds:
        pytest.skip("torch is not installed: the .pt fuzzing needs it as the reference reader (pip install -e '.[torch]')")
