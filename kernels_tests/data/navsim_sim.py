"""An independent numpy implementation of NAVSIM's proposal simulator (its PDMSimulator:
nuPlan's LQR tracker driving a kinematic bicycle at 10 Hz), written from the navsim sources'
structure: explicit least-squares matrices solved with pinv, batched einsums. The Rust
simulator (src/metrics/sim.rs) builds the same normal equations in closed form; the test
`the_simulator_matches_an_independent_numpy_implementation` compares the two.

Usage: navsim_sim.py CASES.json -> prints JSON, per case the states [x, y, heading, v, a,
steer] at t = 0, 0.1, ... s. A case: {"dt": s, "poses": [[x, y, heading], ...] (ego frame,
t = dt, 2dt, ...), "v": m/s, "a": m/s^2, "ay": m/s^2}. The initial steering angle is
atan(L ay / v^2) for |v| > 0.5, else 0 (what a sample carries; NAVSIM reads it from its log).
"""
import json
import sys

import numpy as np

DT = 0.1
L = 3.089
MAX_STEER = np.pi / 3
TAU_A, TAU_S = 0.2, 0.05
H = 10
Q_LON, R_LON = 10.0, 1.0
Q_LAT, R_LAT = np.diag([1.0, 10.0, 0.0]), np.array([[1.0]])
JERK, CURV_RATE, CURV0 = 1e-4, 1e-2, 1e-10
STOP_GAIN, STOP_V = 0.5, 0.2


def norm_angle(a):
    return np.arctan2(np.sin(a), np.cos(a))


def reference(case):
    dt = case["dt"]
    poses = np.array([[0.0, 0.0, 0.0]] + case["poses"], dtype=np.float64)
    poses[:, 2] = np.unwrap(poses[:, 2])
    t_src = np.arange(len(poses)) * dt
    t_end = t_src[-1]
    steps = int(round(t_end / DT))
    t = np.minimum(np.arange(steps + 1) * DT, t_end)
    return np.stack([np.interp(t, t_src, poses[:, k]) for k in range(3)], axis=-1)


def profile(init, deriv):
    return init[..., None] + np.pad(np.cumsum(deriv * DT, axis=-1), [(0, 0), (1, 0)])


def fit_profiles(poses):
    """poses (B, N, 3) -> velocity (B, N-1), curvature (B, N-1)."""
    b, n, _ = poses.shape
    diff = np.diff(poses, axis=1)
    xy, dh = diff[..., :2], norm_angle(diff[..., 2])
    m = n - 1
    # velocity and acceleration: displacement j = (v0 dt + dt^2 sum_{k<j} a_k) * (cos, sin)
    y = xy.reshape(b, -1)
    heading = poses[:, :-1, 2]
    col = np.zeros(y.shape)
    col[:, 0::2], col[:, 1::2] = np.cos(heading), np.sin(heading)
    A = np.repeat(col[..., None] * DT**2, m, axis=2)
    A[..., 0] = col * DT
    upper = np.repeat(np.triu(np.ones((m, m), dtype=bool), k=1), 2, axis=0)
    A[:, upper] = 0.0
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] += np.eye(m - 2)
    band[:, :-1] -= np.eye(m - 2)
    R = np.block([np.zeros((m - 2, 1)), band])
    At = A.transpose(0, 2, 1)
    x = np.einsum("bij,bj->bi", np.linalg.pinv(At @ A + JERK * (R.T @ R)[None]) @ At, y)
    velocity = profile(x[:, 0], x[:, 1:])
    # curvature and its rate: heading change j = (k0 + dt sum_{k<j} k'_k) v_j dt
    A = np.repeat(np.tri(m)[None], b, axis=0)
    A[:, :, 0] = velocity * DT
    A[:, 1:, 1:] *= (velocity * DT**2)[:, None, 1:].transpose(0, 2, 1)
    Q = CURV_RATE * np.eye(m)
    Q[0, 0] = CURV0
    At = A.transpose(0, 2, 1)
    x = np.einsum("bij,bj->bi", np.linalg.pinv(At @ A + Q[None]) @ At, dh)
    return velocity, profile(x[:, 0], x[:, 1:])


def simulate(cases):
    refs = [reference(c) for c in cases]
    assert len({len(r) for r in refs}) == 1, "one horizon per batch"
    ref = np.stack(refs)
    b, n, _ = ref.shape
    vel, curv = fit_profiles(ref)
    # state: x, y, heading, v, a, steer
    s = np.zeros((b, 6))
    for i, c in enumerate(cases):
        v = c["v"]
        s[i, 3], s[i, 4] = v, c["a"]
        if abs(v) > 0.5:
            s[i, 5] = np.clip(np.arctan(L * c["ay"] / v**2), -MAX_STEER, MAX_STEER)
    out = [s.copy()]
    for it in range(n - 1):
        r = ref[:, it]
        lat = -(s[:, 0] - r[:, 0]) * np.sin(r[:, 2]) + (s[:, 1] - r[:, 1]) * np.cos(r[:, 2])
        head = norm_angle(s[:, 2] - r[:, 2])
        idx = min(it + H, vel.shape[1] - 1)
        v_ref = vel[:, idx]
        kap = np.zeros((b, H))
        length = idx - it
        kap[:, :length] = curv[:, it:idx]
        kap[:, length:] = curv[:, idx, None]
        v0 = s[:, 3]
        stop = (v_ref <= STOP_V) & (v0 <= STOP_V)
        Bl = H * DT
        accel = -(Bl * Q_LON * (v0 + 0 - v_ref)) / (Bl * Q_LON * Bl + R_LON)
        vprof = profile(v0, np.repeat(accel[:, None], H, axis=1))[:, :H]
        eye = np.eye(3)
        step = np.tile(eye[None, None], [H, b, 1, 1])
        step[:, :, 0, 1] = vprof.T * DT
        step[:, :, 1, 2] = vprof.T * DT / L
        aff = np.zeros((H, b, 3))
        aff[:, :, 1] = -vprof.T * kap.T * DT
        inp = np.zeros((3, 1))
        inp[2] = DT
        A = np.tile(eye[None], [b, 1, 1])
        B = np.zeros((b, 3, 1))
        g = np.zeros((b, 3))
        for sm, af in zip(step, aff):
            A = np.einsum("bij,bjk->bik", sm, A)
            B = np.einsum("bij,bjk->bik", sm, B) + inp
            g = np.einsum("bij,bj->bi", sm, g) + af
        x0 = np.stack([lat, head, s[:, 5]], axis=-1)
        err = np.einsum("bij,bj->bi", A, x0) + g
        err[:, 1:] = np.arctan2(np.sin(err[:, 1:]), np.cos(err[:, 1:]))
        BtQ = np.einsum("bij,jk->bik", B.transpose(0, 2, 1), Q_LAT)
        inv = -1.0 / (np.einsum("bij,bji->bi", BtQ, B) + R_LAT[0, 0])
        rate = (inv * np.einsum("bij,bj->bi", BtQ, err))[:, 0]
        accel = np.where(stop, -STOP_GAIN * (v0 - v_ref), accel)
        rate = np.where(stop, 0.0, rate)
        # kinematic bicycle with lagged actuators, Euler
        a_new = s[:, 4] + DT / (DT + TAU_A) * (accel - s[:, 4])
        ideal = s[:, 5] + DT * rate
        lagged = s[:, 5] + DT / (DT + TAU_S) * (ideal - s[:, 5])
        rate_new = (lagged - s[:, 5]) / DT
        nxt = s.copy()
        nxt[:, 0] = s[:, 0] + s[:, 3] * np.cos(s[:, 2]) * DT
        nxt[:, 1] = s[:, 1] + s[:, 3] * np.sin(s[:, 2]) * DT
        nxt[:, 2] = norm_angle(s[:, 2] + s[:, 3] * np.tan(s[:, 5]) / L * DT)
        nxt[:, 3] = s[:, 3] + a_new * DT
        nxt[:, 4] = a_new
        nxt[:, 5] = np.clip(s[:, 5] + rate_new * DT, -MAX_STEER, MAX_STEER)
        s = nxt
        out.append(s.copy())
    return np.stack(out, axis=1)


def main():
    cases = json.load(open(sys.argv[1]))
    states = simulate(cases)
    print(json.dumps(states.tolist()))


if __name__ == "__main__":
    main()
