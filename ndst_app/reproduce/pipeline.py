"""`reproduce`: the experiment's stages, then its table, figures and report in one folder."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ndst_app.progress import ProgressBar
from ndst_app.reproduce import figures as F
from ndst_app.reproduce.experiment import (
    A_SOURCE,
    B_SOURCE,
    BDM,
    DRIVE_ORDER,
    LOOKS,
    PB1,
    PB2,
    STYLE_A,
    STYLE_B,
    Experiment,
    ExperimentConfig,
    recordings_summary,
    tests_of,
)
from ndst_app.reproduce.report import FIGURES_DIR, write_report
from ndst_app.reproduce.rows import NDST_TEST, PAPER, STRAIGHT, claims, experiment_rows
from ndst_app.reproduce.table import Column, build_table
from ndst_app.version import code_version

PAPER_SAMPLES = {"A": 41321, "B": 37673}


def display_names(driver: str | None) -> dict[str, str]:
    names = {n: n for n in DRIVE_ORDER}
    if driver:
        names[B_SOURCE] = f"B ({driver})"
    return names


def columns(drives: dict[str, dict[str, Any]], names: dict[str, str]) -> list[Column]:
    refs = {
        A_SOURCE: (),
        PB1: (names[A_SOURCE],),
        B_SOURCE: (),
        PB2: (names[B_SOURCE],),
        BDM: (names[A_SOURCE], names[B_SOURCE]),
    }
    out = []
    for role in DRIVE_ORDER:
        by_test = drives.get(role, {})
        out.append(
            Column(
                name=names[role],
                metrics={t: (d or {}).get("metrics") for t, d in by_test.items()},
                references=refs[role],
                sessions={t: d["session"] for t, d in by_test.items() if d},
            )
        )
    return out


def _load(drives: dict[str, dict[str, Any]], out: Path, test: str, names: dict[str, str]):
    data = []
    for role in DRIVE_ORDER:
        d = drives.get(role, {}).get(test)
        if not d:
            continue
        path = Path(d["session"])
        path = path if path.is_absolute() else out / path
        _, color, ls = LOOKS[role]
        data.append(F.drive_data([path], names[role], color, ls))
    return data


def _pick_track_sessions(paths: Sequence[str], preferred: str = "ndst-train") -> list[str]:
    """The sessions of one track for a track view: ndst-train if recorded there."""
    from ndst_app.data.session import Session

    by_track: dict[str, list[str]] = {}
    for p in paths:
        by_track.setdefault(Path(Session.open(p).meta.track).stem, []).append(p)
    if preferred in by_track:
        return by_track[preferred][:1]
    first = sorted(by_track)[0] if by_track else None
    return by_track[first][:1] if first else []


def experiment_figures(
    out: Path,
    recordings: dict[str, list[str]],
    drives: dict[str, dict[str, Any]],
    training: dict[str, dict[str, Any]],
    names: dict[str, str],
    driver_b: str,
) -> list[F.FigureInfo]:
    from ndst_app.sim.track import load_track

    fig_dir = out / FIGURES_DIR
    a_color, b_color = LOOKS[PB1][1], LOOKS[PB2][1]
    rec = [
        F.drive_data(recordings[STYLE_A], f"A ({STYLE_A}) recordings", a_color),
        F.drive_data(recordings[driver_b], f"B ({driver_b}) recordings", b_color),
    ]
    jobs: list[Callable[[], F.FigureInfo]] = []
    jobs.append(
        lambda: F.gg_grid(
            fig_dir,
            "gg_training.png",
            "G-G diagrams of the training data, per style and road type",
            "Longitudinal (ax, up) against lateral (ay, across) acceleration of every recorded "
            "step, split by the road under the car, as the paper's G-G figure of its data sets; "
            "the outline is the convex hull whose area the table uses.",
            rec,
        )
    )
    ndst = _load(drives, out, NDST_TEST, names)
    straight = _load(drives, out, STRAIGHT, names)
    jobs.append(
        lambda: F.gg_grid(
            fig_dir,
            "gg_test.png",
            "G-G diagrams on ndst-test, per drive and road type",
            "The paper's PB1/PB2 G-G figure, with the source drivers and the BDM alone beside "
            "them; the paper reports PB2's spread at almost three times PB1's.",
            ndst,
            roads=("all", *F.ROAD_TYPES),
            width_px=1400,
            row_px=330,
        )
    )
    jobs.append(
        lambda: F.speed_and_controls(
            fig_dir,
            "straight_speed.png",
            "Straight road: 0 to 30 m/s from standstill",
            "Speed, throttle and brake against distance on straight-10km with a 30 m/s target; "
            "dotted lines in each drive's colour mark where it reached 95 % of the target, "
            "grey dots the paper's 2250 m (PB1) and 500 m (PB2).",
            straight,
            {"PB1": PAPER["straight_to_30_m"][0], "PB2": PAPER["straight_to_30_m"][1]},
        )
    )
    ndst_track = load_track("ndst-test")
    jobs.append(
        lambda: F.curve_exits(
            fig_dir,
            "curve_exits.png",
            "ndst-test: speed and controls around the curve exits",
            "Distance 0 is the end of a curve; dotted lines mark where each drive was back at "
            "95 % of the 20 m/s target, grey dots the paper's 150 m (PB1) and 80 m (PB2).",
            ndst,
            ndst_track,
            paper_marks={
                "PB1": PAPER["curve_exit_to_20_m"][0],
                "PB2": PAPER["curve_exit_to_20_m"][1],
            },
        )
    )
    jobs.append(
        lambda: F.speed_along_track(
            fig_dir,
            "ndst_test_speed.png",
            "ndst-test at a 20 m/s target: speed along the track",
            "The paper's PBs slowed to about 15 m/s before each curve and held it through.",
            ndst,
            ndst_track,
        )
    )
    track_a = _pick_track_sessions(recordings[STYLE_A])
    track_b = _pick_track_sessions(recordings[driver_b])
    view_track = None
    if track_a:
        from ndst_app.data.session import Session

        view_track = load_track(Session.open(track_a[0]).meta.track)
    jobs.append(
        lambda: F.track_view(
            fig_dir,
            "track_training.png",
            f"Training data on {view_track.name if view_track else 'the training track'}: "
            "accelerations along the track",
            "One recording per style seen from above, coloured by the longitudinal "
            "acceleration, as the paper's view of its training data.",
            [
                F.drive_data(track_a, f"A ({STYLE_A})"),
                F.drive_data(track_b, f"B ({driver_b})"),
            ],
            view_track,
        )
    )
    jobs.append(
        lambda: F.track_view(
            fig_dir,
            "track_test.png",
            "ndst-test: accelerations along the track",
            "The source drivers and the PBs on the test track, coloured by the longitudinal "
            "acceleration (the paper's test-drive figure).",
            [d for d in ndst if d.name != names[BDM]],
            ndst_track,
            width_px=1600,
            height_px=600,
        )
    )
    jobs.append(
        lambda: F.training_curves(
            fig_dir,
            "training_curves.png",
            "Training curves of PB1 and PB2",
            "Scaled-action MSE per epoch on the training split and on held-out 10 s chunks of "
            "driving (the validation split); the saved PB is the best validation epoch.",
            {
                f"PB1 ({STYLE_A})": training["PB1"]["history"],
                f"PB2 ({driver_b})": training["PB2"]["history"],
            },
            {f"PB1 ({STYLE_A})": a_color, f"PB2 ({driver_b})": b_color},
        )
    )
    bar = ProgressBar(len(jobs), label="figures", unit=" figures")
    infos = []
    for i, job in enumerate(jobs):
        infos.append(job())
        bar.update(i + 1, infos[-1].file)
    bar.close()
    return infos


def _notes(drives: dict[str, dict[str, Any]], names: dict[str, str], tests: dict) -> list[str]:
    notes = []
    for role in DRIVE_ORDER:
        for test, d in drives.get(role, {}).items():
            if not d:
                continue
            m = d["metrics"]
            spec = tests[test]
            if d.get("stalled"):
                notes.append(
                    f"{names[role]} on {spec.track} stood still and was ended early "
                    f"after {m.get('distance_m', 0):.0f} m."
                )
            if test == STRAIGHT and m.get("dist_to_target_from_standstill_m") is None:
                notes.append(
                    f"{names[role]} never reached 95 % of 30 m/s within "
                    f"{m.get('distance_m') or 0:.0f} m of straight."
                )
            if test == NDST_TEST and m.get("curve_exits_unreached"):
                notes.append(
                    f"{names[role]}: {m['curve_exits_unreached']} of {m['curve_exits_counted']} "
                    "slow curve exits on ndst-test never got back to 95 % of 20 m/s before the "
                    "next curve (left out of the median)."
                )
            if m.get("off_road_events"):
                notes.append(
                    f"{names[role]} left the road {m['off_road_events']} time(s) on {spec.track}."
                )
    return notes


def _refit_text(refit: dict[str, Any] | None) -> str:
    if not refit:
        return " Output layer not refit."
    verdict = "kept" if refit["kept"] else "not kept"
    return (
        f" Output layer refit by least squares with dropout off: validation loss "
        f"{refit['val_loss_before']:.5f} -> {refit['val_loss_after']:.5f} ({verdict})."
    )


def _setup(
    cfg: ExperimentConfig,
    baseline: dict[str, Any],
    rec: dict[str, Any],
    training: dict[str, Any],
    timings: dict[str, float],
    names: dict[str, str],
    driver_b: str,
    load: str,
) -> list[str]:
    b = cfg.budget
    tracks = " and ".join(b.training_tracks)
    bdm = (
        f"the shipped BDM ({baseline['source_dir']}, sha256 {baseline['sha256'][:12]}...), "
        "copied to models/baseline so the report's PBs travel with their BDM"
        if baseline["origin"] == "shipped"
        else f"retrained with --retrain-baseline: {baseline['samples']} samples, at most "
        f"{baseline['epochs']} epochs (sha256 {baseline['sha256'][:12]}...)"
    )
    b_desc = (
        f"B = {cfg.driver}'s own recorded sessions ({len(rec[driver_b]['sessions'])}, on "
        f"{', '.join(rec[driver_b]['tracks'])})"
        if cfg.driver
        else "B = scripted style-b"
    )
    lines = [
        f"Budget '{b.name}': {b.sessions_per_style} x {b.session_s:.0f} s recordings per "
        f"scripted style, PBs for at most {b.pb_epochs} epochs (patience {b.pb_patience}), "
        f"ndst-test drives of {b.ndst_test_distance_m:.0f} m, straight drives of "
        f"{b.straight_distance_m:.0f} m.",
        f"Step 0: {bdm}.",
        f"Step 1: A = scripted style-a, {b_desc}. The scripted drivers recorded on {tracks} "
        "(the training tracks, alternating; the paper recorded on its training track only) "
        "with random target zones (12-30 m/s in 200-450 m zones, a fifth of them 2-4 km at "
        "28-34 m/s, stops and launches from standstill; ndst-train recordings start before "
        f"its 2 km straights): A {rec[STYLE_A]['samples']} samples, B {rec[driver_b]['samples']} "
        f"(the paper: {PAPER_SAMPLES['A']} and {PAPER_SAMPLES['B']}).",
    ]
    for slot, label in (("PB1", "A"), ("PB2", "B")):
        t = training[slot]
        lines.append(
            f"Step 2: {slot} on {label}'s data over the frozen BDM: {t['samples']} samples, "
            f"best validation loss {t['best_val_loss']:.5f} at epoch {t['best_epoch']} of "
            f"{t['epochs_done']} ({t['wall_s']:.0f} s, {t['samples_per_s']:.0f} samples/s)."
            + _refit_text(t.get("head_refit"))
        )
    pb = cfg.pb_config()
    k = pb.longitudinal_scale
    lines.append(
        "PB loss: the authors' target scaling (steering x10)."
        if k == 1.0
        else f"PB loss: option --longitudinal-scale {k:g} (throttle and brake weighed {k:g} "
        "times more than in the authors' scaling; steering x10)."
    )
    if pb.lookahead:
        lines.append(
            "PB inputs: the paper's four and, as an option, the road's curvature 400 m ahead "
            "from the track map (--lookahead)."
        )
    others = [f"{n}={v}" for n, v in cfg.pb_options if n not in ("longitudinal_scale", "lookahead")]
    if others:
        lines.append("PB options over the paper's method: " + ", ".join(others) + ".")
    tests = tests_of(b)
    nt, st = tests[NDST_TEST], tests[STRAIGHT]
    lines.append(
        f"Test: ndst-test, the first {nt.distance_m:.0f} m at a {nt.target_mps:.0f} m/s target "
        f"starting at {nt.start_speed_mps:.0f} m/s; straight-10km, {st.distance_m:.0f} m at "
        f"{st.target_mps:.0f} m/s from standstill (station {st.start_station_m:.0f}). The "
        "source drivers drive the same tests; every drive is a recorded session under drives/."
    )
    order = (
        ("baseline", "step 0"),
        ("record", "step 1"),
        ("train", "step 2"),
        ("test", "tests"),
        ("figures", "figures"),
    )
    spent = ", ".join(f"{label} {timings[k]:.0f} s" for k, label in order if k in timings)
    lines.append(
        f"Duration: {timings.get('total', 0) / 60:.1f} min ({spent}) on {os.cpu_count()} "
        f"cores, {cfg.jobs} parallel drive(s), load average {load} at the start."
    )
    return lines


def reproduce(
    cfg: ExperimentConfig,
    log: Callable[[str], None] | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Run every stage and write the report into cfg.out_dir; returns the results dict."""
    start = time.monotonic()
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    exp = Experiment(cfg, log)
    exp.log(f"ndst-app reproduce ({cfg.budget.name}) into {cfg.out_dir}")
    if cfg.driver:
        exp.person_sessions()  # fail before an hour of work, not after
    with exp.stage("baseline", "step 0: the BDM"):
        baseline = exp.prepare_baseline()
    with exp.stage("record", "step 1: drivers A and B record"):
        recordings = exp.record()
    with exp.stage("train", "step 2: PB1 and PB2 on the frozen BDM"):
        training = exp.train(recordings, baseline["sha256"])
    with exp.stage("test", "test drives"):
        drives = exp.test(training, baseline["sha256"])
    names = display_names(cfg.driver)
    driver_b = cfg.driver or STYLE_B
    table = build_table(experiment_rows(), columns(drives, names))
    roles = {"A": names[A_SOURCE], "B": names[B_SOURCE], "PB1": PB1, "PB2": PB2}
    with exp.stage("figures", "figures"):
        figures = experiment_figures(cfg.out_dir, recordings, drives, training, names, driver_b)
    exp.timings["total"] = time.monotonic() - start
    rec = recordings_summary(recordings, cfg.out_dir)
    banner = {
        "quick": "Quick run (--quick): smaller budgets than the paper's (see Setup); the "
        "numbers show the pipeline and the direction of the effects, not the paper's scale.",
        "tiny": "Tiny run (a test of the pipeline): every number is meaningless.",
    }.get(cfg.budget.name, "")
    results: dict[str, Any] = {
        "kind": "reproduce",
        "title": "NDST reproduced: neural driving style transfer, styles A and B",
        "banner": banner,
        "intro": [
            "The experiment of Kim et al., NDST: a frozen baseline driving model (BDM) and a "
            "Personalized Block per driver (PB1 for style A, PB2 for style B), tested on the "
            "paper's test track at 20 m/s and on a straight road at 30 m/s from standstill. "
            "Each metric is set beside the source driver's own drive of the same test "
            "(style fidelity) and beside the paper's figures."
        ],
        "command": command,
        "code_version": code_version(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "budget": asdict(cfg.budget),
        "quick": cfg.budget.name == "quick",
        "driver": cfg.driver,
        "baseline": baseline,
        "recordings": rec,
        "training": training,
        "tests": {k: asdict(v) for k, v in tests_of(cfg.budget).items()},
        "drives": drives,
        "table": table,
        "claims": claims(table, roles),
        "figures": [asdict(f) for f in figures],
        "timings_s": exp.timings,
        "setup": _setup(cfg, baseline, rec, training, exp.timings, names, driver_b, load),
        "notes": [n for n in (exp.reuse_note(),) if n]
        + exp.notes
        + _notes(drives, names, tests_of(cfg.budget)),
        "reused": exp.reused,
        "files": [
            ("results", "results.json"),
            ("the table", "table.md"),
            ("figures", FIGURES_DIR),
            ("models (BDM copy, PB1, PB2)", "models"),
            ("training recordings", "sessions"),
            ("test drives (sessions with metrics.json)", "drives"),
            ("log", "reproduce.log"),
        ],
        "footer": f"ndst-app {code_version()}; {command}",
    }
    results["paths"] = write_report(cfg.out_dir, results)
    exp.log(f"report: {results['paths']['report']}")
    return results
