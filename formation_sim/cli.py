"""The command line, `formation-sim` (also `python -m formation_sim`): the engine's I/O edge.

formation-sim run SCENARIO --out DIR [--certificates] [--plots] [--duration S] [--scheduler ADDR]
formation-sim theorem SCENARIO [--steps N] [--w-scale C] [--random-w] [--seed S]
formation-sim export RUN [--html FILE] [--mp4 FILE] [--gif FILE] [--fps N] [--speed X]
formation-sim replay RUN [--host H] [--port P]
formation-sim bench [--quick]
formation-sim figures --out DIR [--duration S]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import replace
from pathlib import Path

import numpy as np

from formation_sim.quiet import prepare_solvers
from sim.controllers import CONTROLLERS
from sim.scenario import Scenario, ScenarioError

EXIT_COLLISION = 3
"""`run`'s exit status when a robot touched an obstacle (2 is a scenario error)."""


class UsageError(Exception):
    """A command-line value that cannot be used: exit 2 with its message."""


def writable_dir(path: str) -> Path:
    """The output folder, made if need be and checked by writing to it."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise UsageError(f"--out {path}: cannot write there: {exc.strerror or exc}") from None
    return out


def _cluster(scenario: Scenario, address: str, stack: contextlib.ExitStack) -> tuple[Scenario, Executor]:
    """The robots' SDPs on the Dask cluster at `address`, in as many batches a sample as
    the cluster has threads."""
    from distributed import Client

    from formation_sim.cluster import ClusterExecutor

    try:
        client = stack.enter_context(Client(address, timeout="3s"))
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"--scheduler {address}: cannot reach a Dask scheduler there ({exc})") from exc
    if not client.nthreads():
        raise UsageError(f"--scheduler {address}: the cluster has no workers to solve the SDPs")
    executor = ClusterExecutor(client)
    controller = replace(scenario.controller, workers=sum(client.nthreads().values()))
    return replace(scenario, controller=controller), executor


def cmd_run(args: argparse.Namespace) -> int:
    from formation_sim.files import save_npz_atomic, write_atomic
    from session.session import Session
    from sim.log import certificate_arrays, describe_collision, log_arrays, summary, summary_json
    from sim.scenario_file import find_scenario, load_scenario

    scenario = load_scenario(find_scenario(args.scenario))
    ready_for(scenario)
    if args.certificates and scenario.controller.kind != "paper":
        kind = scenario.controller.kind
        raise UsageError(f"--certificates: the {kind!r} controller solves no SDP (only 'paper' does)")
    out = writable_dir(args.out)  # before the simulation, so that no result is lost
    with contextlib.ExitStack() as stack:
        executor = None
        if args.scheduler is not None:
            scenario, executor = _cluster(scenario, args.scheduler, stack)
        start = time.perf_counter()
        run = stack.enter_context(Session(scenario, executor=executor))  # the live loop's, without threads
        run.run(args.duration)
        sim, wall = run.sim, time.perf_counter() - start
        log, info = log_arrays(sim), summary(sim, wall)

        def write(folder: Path) -> list[Path]:
            save_npz_atomic(folder / "log.npz", log)
            write_atomic(folder / "summary.json", summary_json(info))
            written = [folder / "log.npz", folder / "summary.json"]
            if args.certificates:
                save_npz_atomic(folder / "certificates.npz", certificate_arrays(sim))
                written.append(folder / "certificates.npz")
            if args.plots:
                from formation_sim.plots import write_plots

                edges, u_max = scenario.formation.edges, scenario.params.u_max_array
                written += write_plots(log, sim.obstacles, edges, u_max, folder)
            return written

        try:
            written, lost = write(out), None
        except OSError as exc:
            # --out was writable at the start (writable_dir) and is not now: the run is not
            # thrown away with a traceback, it is written elsewhere and the exit says so.
            spare = Path(tempfile.mkdtemp(prefix="formation-sim-run-"))
            lost = f"--out {out}: cannot write there now ({exc.strerror or exc}); the results are in {spare} instead"
            written = write(spare)
    m = info["metrics"]
    print(
        f"{scenario.name}: {m['simulated_seconds']:.1f} s simulated in {wall:.1f} s "
        f"({m['real_time_factor']:.1f}x real time)"
    )
    clearance = "no obstacles" if m["min_clearance"] is None else f"{m['min_clearance']:.3f} m"
    print(
        f"  min clearance {clearance}, max |u|/u_max {m['max_input_ratio']:.3f}, "
        f"final formation error {m['formation_error']:.4f} m, tracking error {m['tracking_error']:.4f} m"
    )
    if m["controller"] == "paper":
        print(
            f"  SDP median {m['sdp_time_median_ms']:.1f} ms, p95 {m['sdp_time_p95_ms']:.1f} ms, "
            f"fallbacks {m['sdp_fallbacks']}"
        )
    else:
        print(
            f"  controller {m['controller']} (a baseline): median {m['control_time_median_ms']:.2f} ms a step, "
            f"fallbacks {m['sdp_fallbacks']}"
        )
    if m["certificate_misses"]:
        print(
            f"  {m['certificate_misses']} robot-steps' certificates miss the LMI tolerance "
            f"(worst eigenvalue {m['certificate_worst']:.2e} at unit error scale)"
        )
    if m["replan_events"]:
        print(
            f"  replans {m['replans']} (median {m['replan_time_median_ms']:.0f} ms), "
            f"failed attempts {m['replan_failures']}"
        )
        for e in m["replan_events"]:
            print(
                f"    t = {e['t']:.1f} s: {e['reason']}: {e['status']} -> {e['action']} "
                f"({e['solve_time_ms']:.0f} ms, {e['binaries']} binaries, M = {e['steps']})"
            )
    if m["safety_interventions"]:
        print(f"  safety filter braked {m['safety_interventions']} robot-periods short of an obstacle")
    if m["apart_interventions"] or m["giving_way"]:
        print(
            f"  team layer: held {m['apart_interventions']} robot-periods back from another robot, "
            f"{m['giving_way']} robot-periods passing another on the right"
        )
    for path in written:
        print(f"  wrote {path}")
    for c in m["collisions"]:
        print(f"formation-sim: COLLISION: {describe_collision(c)}", file=sys.stderr)
    if lost is not None:
        print(f"formation-sim: error: {lost}", file=sys.stderr)
    if m["collisions"] and not args.allow_collision:
        return EXIT_COLLISION
    return 0 if lost is None else 2


def cmd_theorem(args: argparse.Namespace) -> int:
    from sim.scenario_file import find_scenario, load_scenario
    from sim.theorem import altered, check_theorem, measured_gain

    scenario = load_scenario(find_scenario(args.scenario))
    if scenario.controller.kind != "paper":
        raise UsageError(
            f"theorem: Theorem 1 is the paper's controller's; this scenario's [controller] kind is "
            f"{scenario.controller.kind!r}, a baseline with no certificate"
        )
    ready_for(scenario)
    alter = altered(args.shrink_certificate, args.input_gain)
    res = check_theorem(scenario, args.steps, args.w_scale, args.seed, random_w=args.random_w, alter=alter)
    w_text = f"w uniform in +-{args.w_scale:g}" if args.random_w else f"w = {args.w_scale:g} w* (29)"
    print(f"{w_text}: sum|z|^2 = {res.z_energy:.4f}, gamma^2 r sum|w|^2 = {res.w_energy:.4f}, J*(0) = {res.j0:.4f}")
    print(
        f"sum|z|^2 - gamma^2 r sum|w|^2 = {res.lhs:.4f} {'<=' if res.summed else '>'} J*(0) "
        f"(ratio {res.ratio:.3f}); fallbacks {res.fallbacks}"
    )
    decrease = "J*(k+1) - J*(k) <= -|z(k)|^2 + gamma^2 r |w(k)|^2"
    if res.failures:
        explained = len(res.failures) - len(res.unexplained)
        print(
            f"per-step decrease {decrease} fails at {len(res.failures)} of {res.steps - 1} samples: "
            f"{explained} explained by the input bound (Remark 5), {len(res.unexplained)} unexplained"
        )
        for f in res.failures:
            mark = "" if f.explained else " (UNEXPLAINED)"
            print(f"  k = {f.k}: by {100 * f.excess:.1f}% of J*(k): {f.reason}{mark}")
    else:
        print(f"per-step decrease {decrease} holds at all {res.steps - 1} samples")
    why = [
        *(["a robot fell back"] if res.fallbacks else []),
        *(["the summed inequality fails"] if not res.summed else []),
        *([f"{len(res.unexplained)} unexplained per-step failures"] if res.unexplained else []),
    ]
    print(f"Theorem 1 {'holds' if res.holds else 'FAILS: ' + '; '.join(why)}")
    gain, bound = measured_gain(scenario, args.steps)
    print(f"measured L2 gain from w to z (from rest, worst of 4 signals) {gain:.3f}; gamma sqrt(r) = {bound:.3f}")
    return 0 if res.holds else 1


def _vary(items: list[str]) -> dict[str, object]:
    """--vary NAME=VALUE: numbers, a comma-separated grid (weights), or a word."""
    from sim.sweep import WEIGHT_NAMES

    out: dict[str, object] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ScenarioError(f"--vary {item!r}: expected NAME=VALUE")
        parts = value.split(",")
        try:
            numbers = [float(p) for p in parts]
            out[name] = numbers if len(numbers) > 1 or name in WEIGHT_NAMES else numbers[0]
        except ValueError:
            out[name] = value
    return out


def cmd_sweep(args: argparse.Namespace) -> int:
    from formation_sim.sweep_runner import run_sweep, study_numbers
    from sim.scenario_file import find_scenario, load_scenario
    from sim.sweep import parse_spec

    # SIGTERM ends a sweep as Ctrl-C does: its workers are stopped, what finished is kept.
    signal.signal(signal.SIGTERM, _interrupt)
    base = load_scenario(find_scenario(args.scenario))
    ready_for(base)
    overrides = _vary(args.vary)
    if args.runs is not None:
        overrides["runs"] = args.runs
    if args.seed is not None:
        overrides["seed"] = args.seed
    spec = parse_spec(base.sweep, overrides)
    if spec.runs < len(spec.combinations):
        print(
            f"formation-sim sweep: {spec.runs} runs take only the first {spec.runs} of the "
            f"{len(spec.combinations)} combinations of weights and controllers (--runs {len(spec.combinations)} "
            "takes each once)",
            file=sys.stderr,
        )
    rows = run_sweep(
        base,
        spec,
        writable_dir(args.out),
        workers=args.workers,
        scheduler=args.scheduler,
        duration=args.duration,
        resume=args.resume,
    )
    n = study_numbers(rows)
    ratio = n["hinf_ratio"] or {}
    print(
        f"{n['runs']} runs, {n['failed']} failed; collisions {n['collisions']} (rate {n['collision_rate']}); "
        f"worst clearance {n['worst_clearance']} m (run {n['worst_clearance_run']}); "
        f"H-infinity ratio min {ratio.get('min')}, median {ratio.get('median')}, max {ratio.get('max')}"
    )
    print(f"  wrote {args.out}/runs.csv and {args.out}/report.html")
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_serve(args: argparse.Namespace) -> int:
    try:
        import uvicorn

        from server.app import create_app, initial_scenario
        from server.settings import Settings
    except ImportError as exc:
        print(f"formation-sim: error: the web app needs {exc.name}: pip install -e .", file=sys.stderr)
        return 2
    overrides = {
        k: v
        for k, v in (
            ("host", args.host),
            ("port", args.port),
            ("viser_port", args.viser_port),
            ("scenario", args.scenario),
        )
        if v is not None
    }
    settings = Settings(**overrides)
    scenario = initial_scenario(settings)
    ready_for(scenario)
    app = create_app(settings, scenario)
    link = f"http://{settings.host}:{settings.port}/" + (f"?token={settings.token}" if settings.token else "")
    print(f"formation-sim: open {link} (3D scene on port {settings.viser_port}, API docs at /docs)", flush=True)
    if settings.host not in ("127.0.0.1", "localhost", "::1") and not settings.token:
        print(
            "formation-sim: listening beyond this machine without a token: anyone who reaches the port can "
            "drive the simulator; set FORMATION_SIM_TOKEN (and FORMATION_SIM_ALLOWED_HOSTS for other names)",
            flush=True,
        )
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning")
    return 0


def _recording(source: str) -> dict:
    from session.replay import RecordingError, load_run, recording

    try:
        log, info = load_run(Path(source))
        return recording(log, info)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    except (KeyError, ValueError, TypeError, IndexError) as exc:  # arrays of the wrong shape or kind
        raise UsageError(f"{source}: this log cannot be replayed ({type(exc).__name__}: {exc})") from None


def cmd_export(args: argparse.Namespace) -> int:
    from formation_sim.files import write_atomic

    if not (args.html or args.mp4 or args.gif):
        raise UsageError("say what to write: --html FILE, --mp4 FILE or --gif FILE")
    for path in (args.html, args.mp4, args.gif):
        if path and not Path(path).resolve().parent.is_dir():
            raise UsageError(f"{path}: no such directory to write it in")
        if path and Path(path).is_dir():  # once a traceback (IsADirectoryError), or "unknown extension"
            raise UsageError(f"{path} is a directory: name the file to write, as in {Path(path) / 'run.html'}")
    rec = _recording(args.run)
    if args.html:
        from session.replay import page

        start = time.perf_counter()
        text = page(rec)
        write_atomic(Path(args.html), text)
        print(f"wrote {args.html} ({len(text.encode()) / 1e6:.2f} MB in {time.perf_counter() - start:.2f} s)")
    for path, kind in ((args.mp4, "mp4"), (args.gif, "gif")):
        if path:
            from formation_sim.video import write_video

            start = time.perf_counter()
            try:
                frames = write_video(rec, Path(path), kind, fps=args.fps, speed=args.speed)
            except ValueError as exc:
                raise UsageError(str(exc)) from None
            print(f"wrote {path} ({frames} frames in {time.perf_counter() - start:.1f} s)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Serve the recording's page on this machine until Ctrl-C (nothing is solved)."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    from session.replay import page

    body = page(_recording(args.run)).encode()

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            if self.path.split("?")[0] not in ("/", "/index.html"):
                self.send_error(404, "the replay is at /")
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:  # quiet
            pass

    try:
        httpd = ThreadingHTTPServer((args.host, args.port), Handler)
    except OSError as exc:
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}") from None
    print(
        f"formation-sim: replaying {args.run}: open http://{args.host}:{httpd.server_port}/ (Ctrl-C ends)", flush=True
    )
    try:
        httpd.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        httpd.server_close()
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    warm_solver()  # the SDP bench compares both solvers
    if args.soak is not None:
        from formation_sim.web_bench import run_soak

        for line in run_soak(args.soak, args.soak_records):
            print(line, flush=True)
        return 0
    from formation_sim.bench import run_bench

    for line in run_bench(quick=args.quick):
        print(line, flush=True)
    try:
        from formation_sim.web_bench import run_command_bench, run_web_bench
    except ImportError as exc:  # the engine's figures stand on their own
        print(f"Web app: skipped ({exc})")
        return 0
    for line in [*run_web_bench(quick=args.quick), *run_command_bench(quick=args.quick)]:
        print(line, flush=True)
    return 0


def _positive(text: str) -> float:
    value = float(text)
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _duration(text: str) -> float:
    """Simulated seconds, within the limit a scenario file's `duration` has (TIME_LIMIT):
    `--duration 1e9` once started a run that would never end."""
    from sim.scenario import TIME_LIMIT

    value = _positive(text)
    if value > TIME_LIMIT:
        raise argparse.ArgumentTypeError(f"expected at most {TIME_LIMIT:g} s, as a scenario's duration, got {text}")
    return value


def _natural(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text}")
    return value


def _port(text: str) -> int:
    value = _natural(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"expected a port from 0 to 65535, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation-sim", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="simulate a scenario headless and write the log")
    run.add_argument("scenario", help="scenario TOML file")
    run.add_argument("--out", required=True, help="output directory")
    run.add_argument("--certificates", action="store_true", help="also write certificates.npz")
    run.add_argument("--plots", action="store_true", help="also write PNG figures")
    run.add_argument("--duration", type=_duration, default=None, help="simulated seconds (default: the scenario's)")
    run.add_argument(
        "--allow-collision",
        action="store_true",
        help=f"exit 0 even when a robot touched an obstacle (else {EXIT_COLLISION}; the log is written either way)",
    )
    run.add_argument(
        "--scheduler",
        default=None,
        help="a Dask scheduler address (tcp://HOST:PORT): solve the robots' SDPs on that cluster",
    )
    run.set_defaults(fn=cmd_run)
    th = sub.add_parser("theorem", help="check Theorem 1 on the LPV error model")
    th.add_argument("scenario")
    th.add_argument("--steps", type=lambda s: int(_positive(s)), default=60)
    th.add_argument("--w-scale", type=float, default=1.0, help="w = SCALE w*, the worst disturbance (29)")
    th.add_argument("--random-w", action="store_true", help="w uniform in +-SCALE instead")
    th.add_argument("--seed", type=_natural, default=0)
    th.add_argument(
        "--shrink-certificate",
        type=_positive,
        default=None,
        metavar="C",
        help="alpha2 and Z of every certificate times C: one the theorem does not give (to see the check fail)",
    )
    th.add_argument(
        "--input-gain", type=float, default=None, metavar="G", help="the SDP's inputs times G (to see the check fail)"
    )
    th.set_defaults(fn=cmd_theorem)
    cmp = sub.add_parser("compare", help="one scenario under several controllers: a table, plots and a page")
    cmp.add_argument("scenario")
    cmp.add_argument("--out", required=True, help="output directory")
    cmp.add_argument(
        "--controllers",
        default="paper,kanayama,lqr",
        help="comma-separated, from: " + ", ".join(CONTROLLERS) + " (default: all)",
    )
    cmp.add_argument("--corners", action="store_true", help="also at the 4 corners of the parameter uncertainty box")
    cmp.add_argument("--duration", type=_duration, default=None, help="simulated seconds (default: the scenario's)")
    cmp.set_defaults(fn=cmd_compare)
    sweep = sub.add_parser("sweep", help="Monte Carlo runs and parameter sweeps")
    sweep.add_argument("scenario")
    sweep.add_argument("--out", required=True, help="output directory")
    sweep.add_argument("--runs", type=lambda s: int(_positive(s)), default=None)
    sweep.add_argument("--seed", type=_natural, default=None, help="the sweep's seed (each run's is drawn from it)")
    sweep.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="param_error=uniform|corners|fixed, initial_position=M, initial_heading=RAD, "
        "obstacle_position=M, obstacle_speed=M/S, or a weight grid such as gamma=0.8,1.2,2",
    )
    sweep.add_argument("--workers", type=lambda s: int(_positive(s)), default=None, help="local processes (all cores)")
    sweep.add_argument("--scheduler", default=None, help="a Dask scheduler address (instead of local processes)")
    sweep.add_argument("--duration", type=_duration, default=None, help="simulated seconds per run")
    sweep.add_argument("--resume", action="store_true", help="carry on an interrupted sweep in --out")
    sweep.set_defaults(fn=cmd_sweep)
    serve = sub.add_parser("serve", help="start the interactive simulator (web app)")
    serve.add_argument("--host", default=None, help="address to listen on (default 127.0.0.1)")
    serve.add_argument("--port", type=_port, default=None, help="HTTP port (default 8000)")
    serve.add_argument("--viser-port", type=_port, default=None, help="3D scene port (default 8080)")
    serve.add_argument("--scenario", default=None, help="scenario name or file to start with (default example1)")
    serve.set_defaults(fn=cmd_serve)
    export = sub.add_parser("export", help="a recorded run as one offline HTML page, or as a video")
    export.add_argument("run", help="a run's output directory, a sweep's run directory, or a log.npz")
    export.add_argument("--html", default=None, metavar="FILE", help="the replay page, one self-contained file")
    export.add_argument("--mp4", default=None, metavar="FILE", help="a top-down video (ffmpeg from imageio-ffmpeg)")
    export.add_argument("--gif", default=None, metavar="FILE", help="the same as an animated GIF")
    export.add_argument("--fps", type=lambda s: int(_positive(s)), default=20, help="video frames per second")
    export.add_argument("--speed", type=_positive, default=4.0, help="simulated seconds per video second")
    export.set_defaults(fn=cmd_export)
    replay = sub.add_parser("replay", help="open a recorded run's replay page in the browser (no solver)")
    replay.add_argument("run", help="a run's output directory, a sweep's run directory, or a log.npz")
    replay.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    replay.add_argument("--port", type=lambda s: 0 if s == "0" else _port(s), default=8001, help="port (0: any free)")
    replay.set_defaults(fn=cmd_replay)
    bench = sub.add_parser("bench", help="print speed figures")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.add_argument(
        "--soak", type=_positive, default=None, metavar="MINUTES", help="instead: the server's memory at full speed"
    )
    bench.add_argument("--soak-records", type=lambda s: max(10, _natural(s)), default=14400, help="its record cap")
    bench.set_defaults(fn=cmd_bench)
    figures = sub.add_parser("figures", help="the paper's Figures 1-4 from our runs, with a page beside the paper's")
    figures.add_argument("--out", required=True, help="output directory")
    figures.add_argument("--duration", type=_duration, default=None, help="simulated seconds (default: each example's)")
    figures.set_defaults(fn=cmd_figures)
    warm = sub.add_parser("warm", help="compile the structured SDP solver now (the Dockerfile and CI do)")
    warm.set_defaults(fn=cmd_warm)
    return p


SLOW_LOAD_NOTE = (
    "formation-sim: compiling the structured SDP solver, once per install (about a minute; "
    "numba caches it in sim/__pycache__, or NUMBA_CACHE_DIR when set)"
)


def warm_solver(announce_after: float = 2.0, say: Callable[[str], None] | None = None) -> float:
    """Load the structured SDP solver from numba's cache, or compile it once (about a
    minute, said on stderr when it takes longer than `announce_after` s); seconds taken."""
    from sim import separation, structured_sdp

    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    note = threading.Timer(announce_after, say, (SLOW_LOAD_NOTE,))
    start = time.perf_counter()
    note.start()
    try:
        structured_sdp.warm()
        separation.warm()  # the team layer's kernel: a second to compile, once
    finally:
        note.cancel()
    return time.perf_counter() - start


def ready_for(scenario: Scenario) -> None:
    """The structured solver made ready, said if slow, before a run that uses it starts."""
    if scenario.controller.solver == "structured":
        warm_solver()


def cmd_compare(args: argparse.Namespace) -> int:
    from formation_sim.compare import compare, markdown_table
    from sim.scenario_file import find_scenario, load_scenario

    kinds = [k.strip() for k in args.controllers.split(",")]
    unknown = [k for k in kinds if k not in CONTROLLERS]
    if unknown or len(set(kinds)) < len(kinds):
        raise UsageError(
            f"--controllers: expected distinct names from {', '.join(CONTROLLERS)}, got {args.controllers!r}"
        )
    scenario = load_scenario(find_scenario(args.scenario))
    ready_for(scenario)
    out = writable_dir(args.out)
    try:
        runs, removed = compare(scenario, kinds, out, args.corners, args.duration)
    except OSError as exc:  # a folder of its runs cannot be made (a file in the way): before any run
        raise UsageError(f"--out {out}: cannot write the runs there ({exc.strerror or exc}: {exc.filename})") from None
    if removed:
        runs_word = "run" if len(removed) == 1 else "runs"
        print(
            f"removed {len(removed)} {runs_word} of an earlier compare in {out}, not in this one: {', '.join(removed)}"
        )
    print(markdown_table(runs), end="")
    for name in ("compare.csv", "compare.md", "compare.html", "compare.png"):
        print(f"  wrote {out / name}")
    collided = [f"{r.case}/{r.controller}" for r in runs if r.collided]
    if collided:
        print(f"COLLISION in {', '.join(collided)} (see their summary.json)")
        return EXIT_COLLISION
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    from formation_sim.figures import paper_runs, write_figures

    out = writable_dir(args.out)
    for path in write_figures(paper_runs(args.duration), out):
        print(path)
    return 0


def cmd_warm(args: argparse.Namespace) -> int:
    print(f"structured SDP solver ready ({warm_solver():.1f} s)")
    start = time.perf_counter()
    count = keep_bundled_programs()
    print(f"{count} SDP cone programs of the bundled scenarios kept ({time.perf_counter() - start:.1f} s)")
    return 0


def keep_bundled_programs() -> int:
    """Each bundled scenario's SDP cone programs, at every vertex count Omega_i(k) takes (3
    on straight references, 6 or 12 on curves), built into the program store
    (`formation_sim.program_store`), so that their first runs need no cvxpy; how many."""
    from sim.error_model import b1_matrix, b2_matrix
    from sim.scenario_file import BUNDLED_SCENARIOS, load_scenario
    from sim.sdp import compiled_sdp

    kept = set()
    for path in sorted(BUNDLED_SCENARIOS.glob("*.toml")):
        sc = load_scenario(str(path))
        b1 = b1_matrix(sc.period, sc.params.dbeta_max, sc.controller.model)
        b2 = b2_matrix(sc.period, sc.params.beta_nominal, sc.controller.model)
        for n_vertices in (3, 6, 12):
            compiled_sdp(b1, b2, n_vertices)
            kept.add((b1.tobytes(), b2.tobytes(), n_vertices))
    return len(kept)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    prepare_solvers()
    try:
        return args.fn(args)
    except (ScenarioError, UsageError) as exc:
        print(f"formation-sim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("formation-sim: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The `formation-sim` command: main, then the process ends at once. Python's own exit
    tears down numba's compiled code and LLVM, which took 0.1-0.4 s of every run from the
    shell (Example 1's whole run is 4 s). Every command has finished its work by then: its
    files are written whole and renamed, its threads, pools and clients closed."""
    code = main()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError):  # a reader gone (`| head`) has what it wanted
            stream.flush()
    os._exit(0 if code is None else code)


if __name__ == "__main__":
    entry()
