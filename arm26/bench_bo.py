"""``python -m arm26.bench bo``: milliseconds per Bayesian-optimisation iteration (docs/optim.md).

One BO iteration = refit the GP hyperparameters on all observations + maximise the UCB
acquisition from 30 random restarts, i.e. what ``BayesianOptimizer.ask()`` does.  Measured at
n = 100, 300, 600 observations of the 6-D Hartmann function at uniform random points, single
thread (BLAS limited to one thread with threadpoolctl), side by side with a reference built on
scikit-learn in the same process:

* reference GP: ``GaussianProcessRegressor(ConstantKernel * RBF + WhiteKernel, normalize_y=True)``
  with the same bounds as ``optim`` (the length-scale bounds are the images of the gamma bounds,
  l = 1 / sqrt(2 gamma)), fitted by its own L-BFGS-B, warm-started from the previous fit;
* reference acquisition: 30 uniform restarts of scipy L-BFGS-B on ``-(beta * std - mean)`` from
  ``predict(return_std=True)``, gradients by scipy's default finite differences.

Both sides run the same protocol: observe n random points, one untimed warm-up iteration (the
cold fit), then timed iterations, each followed by telling the proposed point and its value (so
the timed iterations see n, n+1, ... observations).  The medians are reported with their ratio.

Targets (issue 4): at n = 600 at most 50 ms per iteration and at least 50x faster than the
reference.  ``--check`` exits 1 when a target is missed; ``--quick`` is a small smoke run.

Constrained ask (issue 11, item 5; docs/optim.md "Known constraints"): the same n, data on the
Hartmann-6 band |h(x)| <= 0.05 around a curved 5-D manifold (optim.test_functions), three
optimisers asked in turn in the same process on the same data: unconstrained (the baseline of the
ratios), constrained with the analytic band constraint (~1 us a point), and constrained with that
constraint padded by a busy wait to ``--pad-us`` (default 20) microseconds a point, the cost
assumed for the arm's rest-posture constraint.  Target: the padded constrained ask at n = 600 at
most 60 ms.  ``--no-constrained`` skips this part.

The arm's own constrained ask (``--arm RUN.mcap``): the optimiser of a recorded task-mode run
rebuilt after its first ``--n`` episodes exactly as ``--resume`` rebuilds it (arm26.experiment:
recorded state, told values, the rest-posture constraint with its anchors), then ``--iters``
asks timed in CPU time of this process (``time.process_time``, so machine load does not count)
and in wall time, against the unconstrained ask on the same told data, interleaved.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":
    # run as a file, Python puts arm26/ first on sys.path, where modules such as arm26/inspect.py
    # shadow the standard library (numpy imports inspect); import from the repository root
    _HERE = os.path.dirname(os.path.abspath(__file__))
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
    sys.path.insert(0, os.path.dirname(_HERE))

import argparse  # noqa: E402
import contextlib  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from optim.test_functions import hartmann6  # noqa: E402

TARGET_MS_600 = 50.0
TARGET_RATIO_600 = 50.0
TARGET_CONSTRAINED_MS_600 = 60.0
DIM = 6


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m arm26.bench bo",
        description="Milliseconds per BO iteration (GP refit + UCB maximisation) vs scikit-learn.",
    )
    p.add_argument(
        "--n",
        type=int,
        nargs="+",
        default=[100, 300, 600],
        help="numbers of observations (default 100 300 600)",
    )
    p.add_argument(
        "--iters", type=int, default=15, help="timed optim iterations per n (default 15)"
    )
    p.add_argument(
        "--ref-iters",
        type=int,
        default=3,
        help="timed scikit-learn iterations per n (default 3; each takes ~1-2 s at 600)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the data and of both optimisers")
    p.add_argument(
        "--quick", action="store_true", help="small smoke run: n = 50 100, 3 and 1 timed iterations"
    )
    p.add_argument("--no-ref", action="store_true", help="skip the scikit-learn reference")
    p.add_argument(
        "--no-constrained", action="store_true", help="skip the constrained-ask comparison"
    )
    p.add_argument(
        "--pad-us",
        type=float,
        default=20.0,
        help="cost per point of the padded constraint, microseconds (default 20)",
    )
    p.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    p.add_argument("--arm", metavar="RUN.mcap", help="time the constrained ask of a recorded "
                   "task-mode BO run (at the first --n episodes, default 600) instead")
    return p


def _time_optim(X: np.ndarray, y: np.ndarray, iters: int, seed: int) -> list[float]:
    """Seconds per ``ask()`` of optim.BayesianOptimizer after telling (X, y), warm-up untimed."""
    from optim import BayesianOptimizer

    opt = BayesianOptimizer([[0.0, 1.0]] * X.shape[1], seed=seed)
    opt.tell(X, y)
    times = []
    for i in range(iters + 1):
        t0 = time.perf_counter()
        x = opt.ask()
        dt = time.perf_counter() - t0
        if i > 0:  # the first ask is the cold fit: a one-off cost, not an iteration
            times.append(dt)
        opt.tell(x, float(hartmann6(x)))
    return times


def _band_constraints(pad_us: float = 0.0) -> object:
    """The Hartmann-6 band constraint; with ``pad_us`` > 0 each call busy-waits pad_us per row."""
    from optim import Constraints
    from optim.constraints import band
    from optim.test_functions import HARTMANN6_BAND_TOL, hartmann6_band_h

    c = band(hartmann6_band_h, [[0.0, 1.0]] * DIM, HARTMANN6_BAND_TOL)
    if pad_us <= 0.0:
        return c
    calls = {"points": 0}

    def padded(X: np.ndarray) -> tuple:
        end = time.perf_counter() + 1e-6 * pad_us * X.shape[0]
        out = c.fun(X)
        calls["points"] += X.shape[0]
        while time.perf_counter() < end:
            pass
        return out

    return Constraints(padded, c.sample, name="band-padded")


def _time_constrained(n: int, iters: int, seed: int, pad_us: float) -> tuple[list, list, list]:
    """Seconds per ask() at n band observations: unconstrained, constrained, padded constrained.

    The three optimisers see the same data and are asked in turn (one ask each per round, each
    told its own proposal), so machine load hits all three alike; the first ask is untimed.
    """
    from optim import BayesianOptimizer

    band = _band_constraints()
    X = band.sample(np.random.default_rng(seed), n)
    y = hartmann6(X)
    opts = [
        BayesianOptimizer([[0.0, 1.0]] * DIM, seed=seed, constraints=c)
        for c in (None, band, _band_constraints(pad_us))
    ]
    times: list[list[float]] = [[], [], []]
    for opt in opts:
        opt.tell(X, y)
    for i in range(iters + 1):
        for k, opt in enumerate(opts):
            t0 = time.perf_counter()
            x = opt.ask()
            dt = time.perf_counter() - t0
            if i > 0:
                times[k].append(dt)
            opt.tell(x, float(hartmann6(x)))
    return times[0], times[1], times[2]


def _reference_gp(kernel: object | None = None) -> object:
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from optim import GaussianProcess

    if kernel is None:
        gp = GaussianProcess()
        g_lo, g_hi = gp.gamma_bounds
        l_bounds = (1.0 / np.sqrt(2.0 * g_hi), 1.0 / np.sqrt(2.0 * g_lo))
        kernel = ConstantKernel(1.0, gp.alpha_bounds) * RBF(0.5, l_bounds) + WhiteKernel(
            1e-2, gp.noise_bounds
        )
    return GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=0)


def _reference_ask(gpr: object, rng: np.random.Generator, beta: float, restarts: int) -> np.ndarray:
    """argmax of beta * std - mean by scipy L-BFGS-B (numerical gradients) from uniform starts."""
    from scipy.optimize import minimize

    def negative_ucb(u: np.ndarray) -> float:
        mean, std = gpr.predict(u[None, :], return_std=True)
        return -(beta * float(std[0]) - float(mean[0]))

    best_x, best_f = None, np.inf
    for start in rng.random((restarts, DIM)):
        res = minimize(negative_ucb, start, method="L-BFGS-B", bounds=[(0.0, 1.0)] * DIM)
        if res.fun < best_f:
            best_x, best_f = res.x, res.fun
    return np.clip(best_x, 0.0, 1.0)


def _time_reference(X: np.ndarray, y: np.ndarray, iters: int, seed: int) -> list[float]:
    """Seconds per reference iteration (sklearn fit warm-started + 30 L-BFGS-B restarts)."""
    rng = np.random.default_rng(seed + 1)
    gpr = _reference_gp().fit(X, y)  # warm-up: cold fit, untimed
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        gpr = _reference_gp(gpr.kernel_).fit(X, y)
        x = _reference_ask(gpr, rng, beta=0.01, restarts=30)
        times.append(time.perf_counter() - t0)
        X = np.vstack([X, x])
        y = np.append(y, hartmann6(x))
    return times


def _time_arm(path: str, n: int, iters: int) -> tuple[list, list, list]:
    """CPU and wall seconds per constrained ask of a recorded run after n episodes, and the CPU
    seconds of the unconstrained ask on the same told data (interleaved)."""
    from optim import BayesianOptimizer

    from .experiment import _restore, _told
    from .model import load_model_from_string
    from .recording import read_run
    from .tasks import task_from_dict

    run = read_run(path)
    cfg = run.config
    if (cfg.get("constraint") or {}).get("mode") != "task" or cfg["optimizer"] != "bo":
        raise ValueError(f"{path}: not a task-mode BO run")
    if len(run.episodes) < n:
        raise ValueError(f"{path} holds {len(run.episodes)} episodes, fewer than --n {n}")
    model = load_model_from_string(run.model_xml)
    episodes = run.episodes[:n]
    st = _restore(cfg, episodes, model, task_from_dict(cfg["task"]))
    free = BayesianOptimizer([[0.0, 1.0]] * model.n_muscles, seed=cfg["seed"],
                             beta=st.opt.beta, min_distance=st.opt.min_distance,
                             ard=st.opt.ard)
    free.tell(np.array([e["u"] for e in episodes]), np.array([_told(e) for e in episodes]))
    cpu, wall, base = [], [], []
    for i in range(iters + 1):
        c0, w0 = time.process_time(), time.perf_counter()
        st.opt.ask()
        c1, w1 = time.process_time(), time.perf_counter()
        free.ask()
        c2 = time.process_time()
        if i > 0:  # the first asks are the cold fits: untimed
            cpu.append(c1 - c0)
            wall.append(w1 - w0)
            base.append(c2 - c1)
    return cpu, wall, base


def _arm_table(args: argparse.Namespace) -> int:
    n = max(args.n)
    cpu, wall, base = _time_arm(args.arm, n, args.iters)
    c, w, b = (1e3 * statistics.median(t) for t in (cpu, wall, base))
    print(f"constrained ask of {args.arm} after {n} episodes, {args.iters} asks, 1 thread "
          f"({os.cpu_count()} cores, {platform.machine()})")
    print(f"  constrained   CPU {c:.1f} ms (wall {w:.1f} ms)")
    print(f"  unconstrained CPU {b:.1f} ms, same told data: ratio {c / b:.2f}x")
    ok = c <= TARGET_CONSTRAINED_MS_600
    print(f"target at n=600: constrained ask <= {TARGET_CONSTRAINED_MS_600:.0f} ms (CPU): "
          f"{'met' if ok else 'MISSED'} ({c:.1f} ms)" + ("" if n == 600 else f" [n = {n}]"))
    return 1 if args.check and not ok else 0


def _limit_threads() -> contextlib.AbstractContextManager:
    """BLAS limited to one thread for the whole benchmark (both sides)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the table; return the exit code."""
    args = _parser().parse_args(argv)
    if args.quick:
        args.n, args.iters, args.ref_iters = [50, 100], 3, 1
    if min(args.n) < 2 or args.iters < 1 or args.ref_iters < 1:
        print("error: --n must be >= 2 and the iteration counts >= 1", file=sys.stderr)
        return 2
    if args.arm:
        with _limit_threads():
            return _arm_table(args)
    import scipy
    import sklearn

    print(f"BO iteration benchmark: Hartmann-6, uniform random data, seed {args.seed}, 1 thread")
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__},"
        f" scikit-learn {sklearn.__version__}, {os.cpu_count()} cores, {platform.machine()}"
    )
    header = f"{'n':>5} {'optim ms/iter':>14} {'sklearn ms/iter':>16} {'ratio':>8}"
    print(header)
    print("-" * len(header))
    rows = []
    with _limit_threads(), warnings.catch_warnings():
        # the reference GP warns about hyperparameters at their bounds; not our concern here
        warnings.simplefilter("ignore")
        for n in args.n:
            rng = np.random.default_rng(args.seed)
            X = rng.random((n, DIM))
            y = hartmann6(X)
            ours = 1e3 * statistics.median(_time_optim(X, y, args.iters, args.seed))
            ref = (
                None
                if args.no_ref
                else 1e3 * statistics.median(_time_reference(X, y, args.ref_iters, args.seed))
            )
            ratio = None if ref is None else ref / ours
            rows.append((n, ours, ref, ratio))
            ref_s = "-" if ref is None else f"{ref:.0f}"
            ratio_s = "-" if ratio is None else f"{ratio:.0f}x"
            print(f"{n:>5} {ours:>14.1f} {ref_s:>16} {ratio_s:>8}", flush=True)
        crow = None if args.no_constrained else _constrained_table(args)
    code = _verdict(rows, args.check)
    if crow is not None:
        ok = crow <= TARGET_CONSTRAINED_MS_600
        print(
            f"target at n=600: constrained ask (padded to {args.pad_us:g} us/point) <= "
            f"{TARGET_CONSTRAINED_MS_600:.0f} ms: {'met' if ok else 'MISSED'} ({crow:.1f} ms)"
        )
        if args.check and not ok:
            code = 1
    return code


def _constrained_table(args: argparse.Namespace) -> float | None:
    """Print the constrained-ask table; return the padded median at n = 600 (None if not run)."""
    print()
    print(
        "constrained ask: data on the Hartmann-6 band |h| <= 0.05, medians, ratios against the "
        "unconstrained ask on the same data (same process, interleaved)"
    )
    header = (
        f"{'n':>5} {'unconstr. ms':>13} {'constr. ms':>11} {'ratio':>6} "
        f"{'padded ms':>10} {'ratio':>6}"
    )
    print(f"(padded: the constraint costs {args.pad_us:g} us a point)")
    print(header)
    print("-" * len(header))
    at600 = None
    for n in args.n:
        free, con, pad = (
            1e3 * statistics.median(t)
            for t in _time_constrained(n, args.iters, args.seed, args.pad_us)
        )
        print(
            f"{n:>5} {free:>13.1f} {con:>11.1f} {con / free:>5.2f}x {pad:>10.1f} "
            f"{pad / free:>5.2f}x",
            flush=True,
        )
        if n == 600:
            at600 = pad
    return at600


def _verdict(rows: list[tuple], check: bool) -> int:
    at600 = [r for r in rows if r[0] == 600]
    if not at600:
        return 0
    _, ours, _, ratio = at600[0]
    ok_ms = ours <= TARGET_MS_600
    ok_ratio = ratio is None or ratio >= TARGET_RATIO_600
    print(
        f"targets at n=600: <= {TARGET_MS_600:.0f} ms/iter: {'met' if ok_ms else 'MISSED'}"
        f" ({ours:.1f} ms); >= {TARGET_RATIO_600:.0f}x scikit-learn: "
        f"{'not measured' if ratio is None else ('met' if ok_ratio else 'MISSED')}"
        f"{'' if ratio is None else f' ({ratio:.0f}x)'}"
    )
    return 1 if check and not (ok_ms and ok_ratio) else 0


if __name__ == "__main__":
    sys.exit(main())
