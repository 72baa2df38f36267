"""``piezowatch forensics`` imports only what reading and the stages need.

Start-up is the time before the first frame (bench/startup.py measures it); every
module imported on the way is paid on every run, on a 5 s file as on an hour. The
heavy ones a forensics run of one process never uses must stay out of it: this runs
the CLI in a fresh interpreter and lists what it imported.
"""

from __future__ import annotations

import json
import subprocess
import sys

from piezowatch.ingest.mcap_io import RecordingWriter
from piezowatch.models.sim import bench_fleet

# plotly (report.html) and rich (the summary table) are imported once the analysis is done,
# to write its outputs: after the first frame, so not on the start-up's path.
NOT_NEEDED = ("scipy", "pandas", "sklearn", "dask", "fastapi", "pydantic", "uvicorn", "zenoh",
              "httpx", "multiprocessing", "mcap.writer", "xxhash")

PROBE = """
import json, sys
from piezowatch.monitor import cli
try:
    cli.main(sys.argv[1:])
except SystemExit as e:
    code = e.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def test_forensics_in_one_process_imports_nothing_heavy(tmp_path):
    rec = tmp_path / "rec.mcap"
    with RecordingWriter(rec) as w:
        bench_fleet(w, 1, 1.0)
    out = subprocess.run([sys.executable, "-c", PROBE, "forensics", str(rec), "--out", str(tmp_path / "out"),
                          "--jobs", "1", "--no-progress"], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.splitlines()[-1])
    assert got["code"] == 0
    assert "piezowatch.models.features" in got["modules"]   # the stages did run
    heavy = [m for m in NOT_NEEDED if m in got["modules"]]
    assert not heavy, f"imported by a forensics run of one process: {heavy}"


def test_mcap_magic_is_the_libraries():
    from mcap.writer import MCAP0_MAGIC

    from piezowatch.ingest.mcap_io import MAGIC
    assert MAGIC == MCAP0_MAGIC
