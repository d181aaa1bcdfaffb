"""The step a lab would write with the Python tools instead of microswim, timed per frame.

* FilterPy EKF: `filterpy.kalman.ExtendedKalmanFilter` on the same 6-state swimmer model
  (model.md §1.2, smoothed Coulomb friction), with the analytic Jacobian of
  src/model/dynamics.rs, Φ = scipy.linalg.expm(J Δt), the state advanced by the exponential
  Rosenbrock–Euler step x + Δt φ1(J Δt) f(x) (from one expm of the augmented 7×7 matrix, as
  microswim does), and the two position updates.
* SciPy SDC: the thesis's SDRE observer step: a state matrix A(q) (the Jacobian: building it
  is less work than microswim's five-factorisation blend), the filter-form CARE by
  scipy.linalg.solve_continuous_are, the state advanced as above (one expm), and the update
  with the CARE's gain.

Both read the swimmer from the header of a golden run (SI units, as the header gives them) and
step through its frames. Prints one JSON object: median and quartiles of the step time, µs.

    python peers.py tests/data/circle_default.ultrasound.csv [--frames 900] [--repeat 3]
"""

import argparse
import importlib.metadata
import json
import statistics
import time

import numpy as np
import scipy.linalg
from filterpy.kalman import ExtendedKalmanFilter


def read_run(path):
    with open(path) as f:
        header = json.loads(f.readline().lstrip("#").strip())
        cols = f.readline().strip().split(",")
        rows = [dict(zip(cols, line.strip().split(","))) for line in f if line.strip()]
    frames = [
        (float(r["t"]), float(r["x"]), float(r["y"]), float(r["F"]), float(r["tau"]))
        for r in rows
    ]
    return header, frames


class Swimmer:
    """q = [x, ẋ, y, ẏ, φ, φ̇], u = (F, τ); SI."""

    def __init__(self, h):
        self.m, self.i0 = h["m"], h["i0"]
        self.xv1, self.yv2, self.nv3 = h["xv1"], h["yv2"], h["nv3"]
        self.ffr = h["friction"]
        self.v_eps, self.w_eps = h["friction_eps"]

    def f_and_jacobian(self, q, u):
        force, torque = u
        s, c = np.sin(q[4]), np.cos(q[4])
        v1 = c * q[1] + s * q[3]
        v2 = -s * q[1] + c * q[3]
        t1, t2, t3 = np.tanh(v1 / self.v_eps), np.tanh(v2 / self.v_eps), np.tanh(q[5] / self.w_eps)
        k1 = self.ffr[0] * (1 - t1 * t1) / self.v_eps
        k2 = self.ffr[1] * (1 - t2 * t2) / self.v_eps
        k3 = self.ffr[2] * (1 - t3 * t3) / self.w_eps
        b1 = force - self.ffr[0] * t1
        b2 = -self.ffr[1] * t2
        g1 = b1 - self.xv1 * v1
        g2 = b2 - self.yv2 * v2
        m = self.m
        fq = np.array([
            q[1], (c * g1 - s * g2) / m,
            q[3], (s * g1 + c * g2) / m,
            q[5], (torque - self.nv3 * q[5] - self.ffr[2] * t3) / self.i0,
        ])
        d1, d2 = self.xv1 + k1, self.yv2 + k2
        h1 = -g2 - d1 * v2
        h2 = g1 + d2 * v1
        j = np.zeros((6, 6))
        j[0, 1] = j[2, 3] = j[4, 5] = 1.0
        j[1, 1] = -(d1 * c * c + d2 * s * s) / m
        j[1, 3] = j[3, 1] = -(d1 - d2) * s * c / m
        j[3, 3] = -(d1 * s * s + d2 * c * c) / m
        j[1, 4] = (c * h1 - s * h2) / m
        j[3, 4] = (s * h1 + c * h2) / m
        j[5, 5] = -(self.nv3 + k3) / self.i0
        return fq, j


def rosenbrock(q, fq, j, dt):
    """x + Δt φ1(J Δt) f and Φ = e^{J Δt}, from one expm of [[J, f], [0, 0]] Δt."""
    aug = np.zeros((7, 7))
    aug[:6, :6] = j * dt
    aug[:6, 6] = fq * dt
    e = scipy.linalg.expm(aug)
    return q + e[:6, 6], e[:6, :6]


H = np.array([[1.0, 0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0]])


def process_noise(dt):
    q = np.diag([1e-12, 1e-9, 1e-12, 1e-9, 1e-6, 1e-4]) * dt
    return q


def timed(frames, step):
    """Calls step(z, u, dt) for every frame after the first (u: the previous frame's input,
    held over the interval) and returns the time of each call, s."""
    times = []
    prev = frames[0]
    for fr in frames[1:]:
        z = np.array([fr[1], fr[2]])
        u = (prev[3], prev[4])
        dt = fr[0] - prev[0]
        start = time.perf_counter()
        step(z, u, dt)
        times.append(time.perf_counter() - start)
        prev = fr
    return times


def time_ekf(sw, frames, sigma):
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=2)
    ekf.x = np.array([frames[0][1], 0.0, frames[0][2], 0.0, 0.0, 0.0])
    ekf.P = np.diag([1e-8, 1e-6, 1e-8, 1e-6, 0.25, 0.25])
    ekf.R = np.eye(2) * sigma * sigma

    def step(z, u, dt):
        fq, j = sw.f_and_jacobian(ekf.x, u)
        ekf.x, ekf.F = rosenbrock(ekf.x, fq, j, dt)
        ekf.P = ekf.F @ ekf.P @ ekf.F.T + process_noise(dt)
        ekf.update(z, lambda x: H, lambda x: H @ x)

    return timed(frames, step)


def time_sdc(sw, frames, sigma):
    r = np.eye(2) * sigma * sigma
    x = np.array([frames[0][1], 0.0, frames[0][2], 0.0, 0.0, 0.0])

    def step(z, u, dt):
        nonlocal x
        fq, j = sw.f_and_jacobian(x, u)
        # A(q): the Jacobian with a slight heading leak, so that the CARE has a stabilising
        # solution also at rest, where the heading is unobservable (microswim's SDC handles
        # that with its ε-blend and a fallback). Any solvable 6×6 costs the CARE the same.
        a = j.copy()
        a[4, 4] = -1e-2
        # Filter-form CARE: A P + P Aᵀ − P Hᵀ R⁻¹ H P + Q = 0 (the dual of the control CARE).
        p = scipy.linalg.solve_continuous_are(a.T, H.T, process_noise(1.0), r)
        x, _ = rosenbrock(x, fq, j, dt)
        k = p @ H.T @ np.linalg.inv(H @ p @ H.T + r)
        x = x + k @ (z - H @ x)

    return timed(frames, step)


def summary(samples):
    us = sorted(s * 1e6 for s in samples)
    q1, med, q3 = statistics.quantiles(us, n=4)
    return {"median_us": round(med, 2), "q1_us": round(q1, 2), "q3_us": round(q3, 2), "steps": len(us)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    header, frames = read_run(args.run)
    frames = frames[: args.frames]
    sw = Swimmer(header)
    sigma = header.get("noise", {}).get("sigma", 5e-5)
    ekf, sdc = [], []
    for _ in range(args.repeat):
        ekf += time_ekf(sw, frames, sigma)
        sdc += time_sdc(sw, frames, sigma)
    print(json.dumps({
        "filterpy_ekf_step": summary(ekf),
        "scipy_sdc_step": summary(sdc),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "filterpy": importlib.metadata.version("filterpy"),
    }))


if __name__ == "__main__":
    main()
