"""Read a checkpoint written by ntr with the Python safetensors package (numpy backend) and
print each tensor's name, dtype, shape and sum, then the metadata."""
import sys

from safetensors import safe_open

with safe_open(sys.argv[1], framework="numpy") as f:
    for name in sorted(f.keys()):
        t = f.get_tensor(name)
        print(name, t.dtype, list(t.shape), float(t.astype("float64").sum()))
    for k, v in sorted((f.metadata() or {}).items()):
        print("meta", k, v)
