"""What glibc's page faults cost the learned denoisers, and what keeping freed memory buys.

Each round times KPCN (the tracer's frame; the same frame without the direct/indirect
split, as other renderers' files come; and without the variance too, as Cycles' files come,
estimated first by ``api.complete`` and timed with it) and OIDN at 512x512 (``studies.kpcn_eval``'s timing:
medians of 5 runs after a warm-up) in two fresh processes, one with
``jaxdenoise.memory.retain_freed_memory`` (what the command line does) and one without
(``--release-memory``), in turn; the table gives the median over rounds of each.

    python -m studies.memory [--rounds 3]
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from studies import common

KEYS = ("kpcn_median_s", "kpcn_nosplit_median_s", "kpcn_novar_median_s", "oidn_median_s")


def timing(retain: bool) -> dict:
    """kpcn_eval's timing figures from a process of its own."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "t.json"
        cmd = [sys.executable, "-m", "studies.kpcn_eval", "--no-eval", "--json", str(out)]
        subprocess.run(cmd + ([] if retain else ["--release-memory"]), check=True,
                       capture_output=True)
        return json.loads(out.read_text())["timing"]


def main(argv=None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--rounds", type=int, default=3, help="processes per setting")
    a = p.parse_args(argv)
    report = common.Report("memory", a.out, {"rounds": a.rounds, "size": 512},
                           title="Page faults: glibc's allocator as it is, and keeping freed "
                                 "memory")
    runs = {True: [], False: []}
    for _ in range(a.rounds):
        for retain in (False, True):
            runs[retain].append(timing(retain))
    rows = []
    for retain in (False, True):
        row = {"allocator": "retain_freed_memory" if retain else "glibc default"}
        for k in KEYS:
            row[k] = statistics.median(r[k] for r in runs[retain])
        row["kpcn / oidn"] = row["kpcn_median_s"] / row["oidn_median_s"]
        row["kpcn no split / oidn"] = row["kpcn_nosplit_median_s"] / row["oidn_median_s"]
        row["kpcn no split, no variance / oidn"] = (row["kpcn_novar_median_s"]
                                                    / row["oidn_median_s"])
        rows.append(row)
    report.text("Seconds per 512x512 frame (medians over rounds of the per-process medians); "
                "the ratios are within each setting, OIDN timed in the same process.")
    report.table(rows)
    per_round = [{"round": i, "setting": "retain" if s else "default",
                  **{k: runs[s][i][k] for k in KEYS}}
                 for i in range(a.rounds) for s in (False, True)]
    report.table(per_round, stem="memory_rounds")
    print(report.write())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
