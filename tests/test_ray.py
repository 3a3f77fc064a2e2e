"""The Ray backend on a real local Ray cluster (``ray start --head`` on 127.0.0.1).

The cluster runs inside a fresh network namespace (``unshare -n``) that has only the loopback
interface, so every Ray process talks over 127.0.0.1 and nothing else, with Ray's token
authentication on. Skipped, with the reason, where ray is not installed or no namespace can be made.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[test]' or '.[ray]')")

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))
PORT = 6391
ID_FIELDS = {"policy_run", "expert_run", "rollout_run"}  # config fields that hold a run id

SCRIPT = r"""
set -e
ip link set lo up
"$RAY" start --head --node-ip-address=127.0.0.1 --port={port} --num-cpus=2 --include-dashboard=false \
    --disable-usage-stats --temp-dir="$RAY_TMP" > "$RAY_TMP/start.log" 2>&1
trap '"$RAY" stop --force > /dev/null 2>&1 || true' EXIT
"$PY" -m capctl run --exp 1 --profile smoke --no-table --backend ray --address 127.0.0.1:{port}
"""


def _namespace_ok() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0


def _rows(results: Path):
    """The database's runs, evaluations and jobs, with every run id replaced by what the run is.

    Two workers (local or Ray) create runs in whichever order their jobs reach that point, so a
    run's integer id, and the names and configs of the runs made from it (``eval__run4``,
    ``"policy_run": 4``), depend on timing. Each id is replaced by the referenced run's own
    canonical name, built the same way from its parents, so two backends compare equal exactly when
    they made the same runs from the same parents with the same configs."""
    con = sqlite3.connect(results / "capctl.db")
    by_id = {i: (kind, name, status, json.loads(config))
             for i, kind, name, status, config in con.execute("select id, kind, name, status, config from runs")}
    canon: dict[int, str] = {}

    def name_of(i: int) -> str:
        if i not in canon:
            canon[i] = re.sub(r"(run|expert)(\d+)", lambda m: f"{m[1]}<{name_of(int(m[2]))}>", by_id[i][1])
        return canon[i]

    def config_of(i: int) -> dict:
        return {k: (f"<{name_of(v)}>" if k in ID_FIELDS and v is not None else v) for k, v in by_id[i][3].items()}

    runs = sorted((kind, name_of(i), status, config_of(i)) for i, (kind, _, status, _) in by_id.items())
    evals = sorted((name_of(i), *row) for i, *row in con.execute(
        "select run_id, state_index, rms_deg, duty_cycle, max_deg, min_deg from eval_results"))
    jobs = con.execute("select stage, label, status from jobs order by label").fetchall()
    con.close()
    return runs, evals, jobs


@pytest.mark.slow  # about 100 s on CI (a Ray head and two smoke pipelines): beyond the default suite's budget
def test_smoke_pipeline_through_ray_matches_local_backend(tmp_path):
    if not _namespace_ok():
        pytest.skip("cannot create a network namespace (unshare -n) to keep Ray on loopback")
    ray_res, local_res = tmp_path / "ray", tmp_path / "local"
    ray_tmp = Path(tempfile.mkdtemp(prefix="capctl-ray-"))
    env = {**os.environ, "CAPCTL_RESULTS": str(ray_res), "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token",
           "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY": RAY, "PY": sys.executable, "RAY_TMP": str(ray_tmp)}
    try:
        r = subprocess.run(["unshare", "-n", "bash", "-c", SCRIPT.format(port=PORT)], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=600)
        log = (ray_tmp / "start.log").read_text() if (ray_tmp / "start.log").exists() else ""
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert r.returncode == 0, r.stdout + r.stderr + log
    assert "ray: 6 job(s) done" in r.stdout
    env_local = {**os.environ, "CAPCTL_RESULTS": str(local_res)}
    r = subprocess.run([sys.executable, "-m", "capctl", "run", "--exp", "1", "--profile", "smoke", "--no-table",
                        "--workers", "2"], cwd=ROOT, env=env_local, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    ray_rows, local_rows = _rows(ray_res), _rows(local_res)
    assert ray_rows[0] == local_rows[0]  # the same runs, from the same parents, with the same configs
    assert ray_rows[1] == local_rows[1]  # the same evaluation numbers, exactly
    assert ray_rows[2] == local_rows[2] and {s for *_, s in ray_rows[2]} == {"done"}
