#!/usr/bin/env bash
# The small-preset training step (batch 8) in ntr (release, `cargo bench --bench model`) and
# in PyTorch on this CPU (benches/peer/ntr_small.py, 2 threads), back to back in alternating
# rounds (default 3), and the median ratio ntr / PyTorch with the machine's load average at
# each measurement. Not part of CI.
# Usage: bash benches/peer/run.sh [TORCH_STEPS] [ROUNDS]
# (NTR_PEER_PROFILE=dev benches the dev profile instead of release, e.g. with no release build.)
set -euo pipefail
cd "$(dirname "$0")/../.."
steps="${1:-10}"
rounds="${2:-3}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/ntr-xdg}"
mkdir -p "$XDG_RUNTIME_DIR"
[ -f .ci/ensure-deps ] && source .ci/ensure-deps

profile=(${NTR_PEER_PROFILE:+--profile "$NTR_PEER_PROFILE"})
cargo bench --bench model "${profile[@]}" --no-run
jsonl=target/bench/model.jsonl
results=$(mktemp)
trap 'rm -f "$results"' EXIT
for r in $(seq "$rounds"); do
    load=$(cut -d' ' -f1 /proc/loadavg)
    before=$(if [ -f "$jsonl" ]; then wc -l < "$jsonl"; else echo 0; fi)
    cargo bench --bench model "${profile[@]}" -- "small b8" >&2
    ntr_line=$(tail -n +"$((before + 1))" "$jsonl" | grep '"name":"small"' | tail -1)
    [ -n "$ntr_line" ] || { echo "run.sh: no small b8 line in $jsonl" >&2; exit 1; }
    torch_load=$(cut -d' ' -f1 /proc/loadavg)
    torch_line=$(python3 benches/peer/ntr_small.py bench --steps "$steps" --threads 2 --batch 8 | tail -1)
    echo "$r $load $torch_load $ntr_line" >> "$results"
    echo "$r $load $torch_load $torch_line" >> "$results"
done

python3 - "$results" <<'PY'
import json, os, statistics, sys
rows = [l.split(" ", 3) for l in open(sys.argv[1]).read().splitlines()]
rounds = {}
for r, load, tload, line in rows:
    j = json.loads(line)
    key = "torch" if "torch" in j else "ntr"
    rounds.setdefault(r, {})[key] = (j, float(load if key == "ntr" else tload))
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
print(f"machine: {os.cpu_count()} CPUs ({cpu}), load average now {os.getloadavg()[0]:.2f}")
ratios = []
for r in sorted(rounds, key=int):
    (n, nl), (t, tl) = rounds[r]["ntr"], rounds[r]["torch"]
    ratio = n["step_ms"] / t["step_ms"]
    ratios.append(ratio)
    print(f"round {r}: ntr {n['step_ms']:8.1f} ms (load {nl:.2f})  pytorch {t['step_ms']:8.1f} ms (load {tl:.2f}; torch {t['torch']}, {t['threads']} threads)  ratio {ratio:.2f}")
(n, _), (t, _) = rounds[sorted(rounds, key=int)[0]]["ntr"], rounds[sorted(rounds, key=int)[0]]["torch"]
print(f"ntr adapter {n['adapter']}, {os.environ.get('NTR_PEER_PROFILE', 'release')} build")
print(f"median ratio ntr / pytorch = {statistics.median(ratios):.2f} over {len(ratios)} rounds")
PY
