#!/usr/bin/env bash
# Mutation testing of evmap's core modules with cosmic-ray (https://github.com/sixty-north/cosmic-ray).
#
#   bash scripts/mutation.sh                 # every module below, every mutant (hours on 2 cores)
#   bash scripts/mutation.sh ds 150          # one module, a uniform random sample of 150 mutants (seed 0)
#
# cosmic-ray mutates the file IN PLACE while it runs: run it in a clone with its own set-up
# (git clone . /tmp/mut && cd /tmp/mut && bash scripts/setup.sh && bash scripts/mutation.sh ...),
# never in a tree you are editing. Results: runs/mutation/<module>.sqlite and a report per module
# (killed / survived / incompetent; the score excludes nothing by itself: equivalent mutants are
# triaged by hand, see docs/development.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
[ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
"$PY" -c "import cosmic_ray" 2>/dev/null || .venv/bin/pip install -q cosmic-ray

declare -A MODULE=(
  [ds]="mapping/ds.py|tests/mapping/test_ds.py"
  [fusion]="mapping/fusion.py|tests/mapping/test_fusion_decode.py tests/mapping/test_ds.py tests/mapping/test_voxel_map.py tests/mapping/test_bookkeeping.py tests/mapping/test_recursive.py"
  [voxel_map]="mapping/voxel_map.py|tests/mapping/test_voxel_map.py tests/tools/test_outputs.py tests/mapping/test_bookkeeping.py tests/mapping/test_kernels.py"
  [kernels]="mapping/kernels.py|tests/mapping/test_kernels.py tests/mapping/test_voxel_map.py tests/mapping/test_bookkeeping.py"
  [evaluation]="mapping/evaluation.py|tests/mapping/test_bookkeeping.py tests/mapping/test_metrics.py"
  [perceiver]="perception/perceiver.py|tests/perception/test_perceiver.py tests/tools/test_option_wiring.py tests/perception/test_predictions.py tests/perception/test_losses_and_nets.py"
  [pipeline]="tools/stages|tests/tools/test_option_wiring.py tests/tools/test_outputs.py tests/test_cli.py tests/tools/test_pipeline_effects.py tests/tools/test_rerun_view.py"
)
names=${1:-"ds fusion voxel_map kernels evaluation perceiver pipeline"}
sample=${2:-0}
mkdir -p runs/mutation
for name in $names; do
  IFS='|' read -r path tests <<<"${MODULE[$name]}"
  cfg=runs/mutation/$name.toml db=runs/mutation/$name.sqlite
  cat >"$cfg" <<TOML
[cosmic-ray]
module-path = "$path"
timeout = 120.0
excluded-modules = []
test-command = "$PY -m pytest -x -q -p no:cacheprovider -p no:logging $tests"

[cosmic-ray.distributor]
name = "local"
TOML
  rm -f "$db"
  .venv/bin/cosmic-ray init "$cfg" "$db"
  if [ "$sample" -gt 0 ]; then  # keep a uniform random sample of the mutants
    "$PY" - "$db" "$sample" <<'PYCODE'
import random, sqlite3, sys
db, n = sys.argv[1], int(sys.argv[2])
con = sqlite3.connect(db)
ids = [r[0] for r in con.execute("select job_id from work_items")]
drop = set(ids) - set(random.Random(0).sample(ids, min(n, len(ids))))
con.executemany("delete from mutation_specs where job_id = ?", [(i,) for i in drop])
con.executemany("delete from work_items where job_id = ?", [(i,) for i in drop])
con.commit()
print(f"mutation: {name} kept {len(ids) - len(drop)} of {len(ids)} mutants" if (name := db) else "")
PYCODE
  fi
  .venv/bin/cosmic-ray baseline "$cfg" || { echo "baseline tests fail for $name" >&2; exit 1; }
  .venv/bin/cosmic-ray exec "$cfg" "$db"
  .venv/bin/cr-report "$db" --show-pending | tail -4 | tee runs/mutation/$name.txt
  git checkout -- "$path"  # in case a run was interrupted mid-mutant
done
