#!/usr/bin/env bash
# Plant each of issue 23's six bugs, one at a time, in a scratch copy of dbsope/ and tests/ (the working tree is
# never touched), run the tests that must catch it and print which failed; the copy is reverted after each.
#   bash tests/mutation/plant_issue23.sh        (≈ 2 CPU-min; results in docs/mutation.md)
set -u
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
SCRATCH=$(mktemp -d)
trap 'rm -rf "$SCRATCH"' EXIT
cp -r "$REPO/dbsope" "$REPO/tests" "$REPO/pyproject.toml" "$SCRATCH/"
ln -s "$REPO/data" "$SCRATCH/data"
cd "$SCRATCH"
export PYTHONPATH=$SCRATCH DBSOPE_QUIET=1 TQDM_DISABLE=1 MPLBACKEND=Agg OMP_NUM_THREADS=1
PY=$REPO/.venv/bin/python
plant() {  # name file sed-expr tests...
  local name=$1 file=$2 expr=$3; shift 3
  cp "$REPO/$file" "$file"
  sed -i "$expr" $file
  if cmp -s "$REPO/$file" "$file"; then echo "### $name: PLANT DID NOT APPLY"; return; fi
  echo "### $name: $(diff "$REPO/$file" "$file" | grep '^>' | head -2 | tr -s ' ')"
  timeout 600 nice -n 10 $PY -m pytest -q -p no:cacheprovider -o addopts= -rf "$@" 2>&1 | grep -E "^FAILED|passed|failed" | sed 's/ - .*//'
  cp "$REPO/$file" "$file"
}
plant "EI >= 200 ms -> >" dbsope/bgm/biomarkers.py 's/(onsets >= score_from_ms)/(onsets > score_from_ms)/' tests/test_ei_boundaries.py tests/test_biomarkers.py
plant "EI <= tmax-25 -> <" dbsope/bgm/biomarkers.py 's/(onsets <= t_end_ms - response_ms)/(onsets < t_end_ms - response_ms)/' tests/test_ei_boundaries.py tests/test_biomarkers.py
plant "verify() ignores MANIFEST hashes" dbsope/cache_manifest.py 's/elif sha256_file(path) != info\["sha256"\]:/elif False:/' tests/test_cache_manifest_hashes.py tests/test_cache.py
plant "allow_pickle=True" dbsope/io.py 's/allow_pickle=False) as z/allow_pickle=True) as z/' tests/test_no_pickle.py tests/test_cache.py tests/test_data.py
plant "torch.load(weights_only=False) policy.pt" dbsope/agents/training.py '298s/weights_only=True/weights_only=False/' tests/test_no_pickle.py
plant "torch.load(weights_only=False) DL-MDP checkpoint" dbsope/ope/dlmdp.py 's/payload = torch.load(Path(path), map_location="cpu", weights_only=True)/payload = torch.load(Path(path), map_location="cpu", weights_only=False)/' tests/test_no_pickle.py
plant "torch.load(weights_only=False) Algorithm-1 resume" dbsope/experiments/ope_rl.py 's/payload = torch.load(path, map_location="cpu", weights_only=True)/payload = torch.load(path, map_location="cpu", weights_only=False)/' tests/test_no_pickle.py
plant "SMC 14 -> 15.5 Hz" dbsope/bgm/params.py 's/smc_rate_scale_hz: float = 0.56/smc_rate_scale_hz: float = 0.62/' tests/test_bgm_standard_error.py tests/test_stimulus_statistics.py tests/test_bgm_fidelity.py tests/test_bgm_kernel.py
