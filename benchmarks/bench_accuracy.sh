#!/usr/bin/env bash
# Accuracy on the field's benchmarks (Princeton protocol), as in the README's results table:
# runs `hkmatch bench` with the library's defaults on every dataset folder present and prints
# each summary table (ours beside the published methods). Resumable: re-running the same
# command skips the pairs already in OUT/<set>/results.jsonl.
#
#   bash benchmarks/bench_accuracy.sh [OUT]        (default OUT: bench-out)
set -euo pipefail
data="${HKMATCH_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data}"
out="${1:-bench-out}"
ref="$data/scb_reference_results.tsv"
echo "machine : $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "versions: $(python -c 'import hkmatch, numpy, scipy; print("hkmatch", hkmatch.__version__, "numpy", numpy.__version__, "scipy", scipy.__version__)')"
for set in scape tosca faust_r tosca_r; do
  [ -f "$data/$set/pairs.tsv" ] || { echo "skip $set: no $data/$set/pairs.tsv"; continue; }
  start=$(date +%s)
  hkmatch bench "$data/$set" -o "$out/$set" --reference "$ref" --quiet
  echo; echo "== $set ($(( $(date +%s) - start )) s wall)"
  sed -n '/^| method/,/^$/p' "$out/$set/summary.md"
done
echo "reproduce: bash benchmarks/bench_accuracy.sh $out"
