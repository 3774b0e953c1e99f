#!/usr/bin/env bash
# The small-preset training step (batch 8) in ntr (release, `cargo bench --bench model`) and
# in PyTorch on this CPU (benches/peer/ntr_small.py, 2 threads), back to back, and the ratio
# ntr / PyTorch. Not part of CI. Usage: bash benches/peer/run.sh [TORCH_STEPS]
# (NTR_PEER_PROFILE=dev benches the dev profile instead of release, e.g. with no release build.)
set -euo pipefail
cd "$(dirname "$0")/../.."
steps="${1:-10}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/ntr-xdg}"
mkdir -p "$XDG_RUNTIME_DIR"
[ -f .ci/ensure-deps ] && source .ci/ensure-deps

profile=(${NTR_PEER_PROFILE:+--profile "$NTR_PEER_PROFILE"})
cargo bench --bench model "${profile[@]}" --no-run
jsonl=target/bench/model.jsonl
before=$(if [ -f "$jsonl" ]; then wc -l < "$jsonl"; else echo 0; fi)
cargo bench --bench model "${profile[@]}" -- "small b8"
ntr_line=$(tail -n +"$((before + 1))" "$jsonl" | grep '"name":"small"' | tail -1)
[ -n "$ntr_line" ] || { echo "run.sh: no small b8 line in $jsonl" >&2; exit 1; }

torch_line=$(python3 benches/peer/ntr_small.py bench --steps "$steps" --threads 2 --batch 8 | tail -1)
echo "$torch_line"

python3 - "$ntr_line" "$torch_line" <<'EOF'
import json, os, sys
ntr, pt = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
print(f"ntr     step {ntr['step_ms']:8.1f} ms  ({ntr['adapter']}, {os.environ.get('NTR_PEER_PROFILE', 'release')} build)")
print(f"pytorch step {pt['step_ms']:8.1f} ms  (torch {pt['torch']}, {pt['threads']} threads)")
print(f"ratio ntr / pytorch = {ntr['step_ms'] / pt['step_ms']:.2f}")
EOF
