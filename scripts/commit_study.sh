#!/usr/bin/env bash
# Commit the finished runs of a study directory (config.json, summary.json, metrics.csv; failed runs'
# error.json) and its index, never checkpoints or TensorBoard files, with the result pages that quote the
# study regenerated (qbins docs --write). Usage: scripts/commit_study.sh DIR [MESSAGE]
set -euo pipefail
dir=${1:?study directory}
msg=${2:-"Study $dir: finished runs"}
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
files=()
while IFS= read -r -d '' s; do
  run=$(dirname "$s")
  for f in config.json summary.json metrics.csv; do [[ -f "$run/$f" ]] && files+=("$run/$f"); done
done < <(find "$dir" -name summary.json -print0)
while IFS= read -r -d '' e; do files+=("$e" "$(dirname "$e")/config.json"); done < <(find "$dir" -name error.json -print0)
for f in results.csv study.json; do [[ -f "$dir/$f" ]] && files+=("$dir/$f"); done
git add -- "${files[@]}"
# the pages that quote a study's plan (qbins:verdict blocks) regenerated from this checkout's qbins, in the
# same commit, so that `qbins docs --check` holds at every commit; a failure here leaves them as they were
pages=()
if PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" python -m qbins.cli docs --write >/dev/null 2>&1; then
  while IFS= read -r page; do pages+=("$page"); done < <(git diff --name-only -- README.md docs/*.md)
  [[ ${#pages[@]} -gt 0 ]] && git add -- "${pages[@]}"
else
  echo "commit_study: qbins docs --write failed: the result pages are as they were (run it by hand)" >&2
fi
git commit -q -m "$msg" -- "$dir" "${pages[@]}" 2>/dev/null || git commit -q -m "$msg"
echo "committed $(find "$dir" -name summary.json | wc -l) finished runs of $dir"
