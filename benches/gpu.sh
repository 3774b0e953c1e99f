#!/usr/bin/env bash
# The GPU script: run it on a machine with a GPU (under 5 minutes there), then put the card's
# figures in docs/benchmarks.md with its name. In order: `ntr info`, `ntr selftest` (every
# kernel family against an f64 reference and a training step), the kernel bench with the
# GPU-sized cases (matmul 4096^3, the ViT shapes, attention over 1k and 4k tokens, LayerNorm
# GB/s), the model bench for both presets, and the PyTorch peer's small b8 step on the same
# card when torch has CUDA. Everything printed is also kept under target/bench/gpu-TIME/.
# Usage: bash benches/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out="target/bench/gpu-$(date -u +%Y%m%dT%H%M%SZ)"
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/ntr-xdg}"
mkdir -p "$XDG_RUNTIME_DIR"
log() { echo "== $*" | tee -a "$out/summary.txt"; }

cargo build --release --bin ntr
log "ntr info"
./target/release/ntr info | tee "$out/info.txt"
log "ntr selftest"
./target/release/ntr selftest --json "$out/selftest.json" | tee "$out/selftest.txt"
log "kernel bench (NTR_BENCH_LARGE=1)"
NTR_BENCH_LARGE=1 cargo bench --bench kernels 2>&1 | tee "$out/kernels.txt"
log "model bench (small, vit-s14)"
cargo bench --bench model 2>&1 | tee "$out/model.txt"
cp target/bench/kernels.jsonl target/bench/model.jsonl "$out/" 2>/dev/null || true
if python3 -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    log "PyTorch peer, small b8 on cuda"
    python3 benches/peer/ntr_small.py bench --device cuda --steps 20 --batch 8 | tee "$out/peer.txt"
else
    log "PyTorch peer skipped: no torch with CUDA here"
fi
log "done: $out"
