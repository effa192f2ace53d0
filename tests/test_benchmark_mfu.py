"""launch/benchmark.py's MFU: the device peaks it divides by, chosen by `device_kind` (run in a
subprocess: the launcher defines absl flags at import)."""

import json
import subprocess
import sys
from pathlib import Path

LAUNCH = Path(__file__).resolve().parents[1] / "launch"
KINDS = ["NVIDIA H100 80GB HBM3", "NVIDIA H200", "NVIDIA A100-SXM4-40GB", "TPU v4", "TPU v5 lite", "TPU v5", "TPU v5p",
         "TPU v6 lite", "cpu"]


def test_device_peaks_by_kind():
    program = (f"import json, sys; sys.path.insert(0, {str(LAUNCH)!r}); import benchmark; "
               f"print(json.dumps([[benchmark.device_peak_flops(k, d) for d in ('bfloat16', 'float32')] for k in {KINDS!r}]))")
    out = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, check=True).stdout
    peaks = dict(zip(KINDS, json.loads(out.splitlines()[-1])))
    assert peaks["NVIDIA H100 80GB HBM3"] == [989e12, 67e12] and peaks["NVIDIA A100-SXM4-40GB"] == [312e12, 19.5e12]
    assert peaks["TPU v5 lite"] == [197e12] * 2 and peaks["TPU v5"] == peaks["TPU v5p"] == [459e12] * 2  # v5e is not v5p
    assert peaks["TPU v4"] == [275e12] * 2 and peaks["TPU v6 lite"] == [918e12] * 2
    assert peaks["cpu"] == [None, None]  # no MFU column on a CPU
