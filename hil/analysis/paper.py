"""`hil paper`: the paper's experiments reproduced on this project's plant and control laws.

Each experiment returns the data behind its figure (a JSON-ready dict) and draws the figure. The JSON
files are a public interface; their keys are documented in README.md.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ecu.calibration import CalibrationTable
from hil.errors import ConfigError
from hil.scenarios import scenario
from hil.sim.experiments import calibrate, fixed_current, ramp_to, sweep
from hil.sim.lockstep import RunResult, run
from plant.params import TEMPERATURE_PRESETS, VALVE1, valve_preset

MPA = 1.0e6
MA = 1.0e-3

#: Table 2 of the paper, RMSE [MPa]
PAPER_TABLE2 = {"pwm": 5.292e-2, "ol-lpd": 1.218e-2, "smc": 1.526e-2, "smc-lpd": 5.866e-3}
TABLE2_METHODS = ("pwm", "ol-lpd", "smc", "smc-lpd")
#: Table 2's rows: the paper's four methods and this project's self-calibrating law (no paper figure)
TABLE2_ROWS = (*TABLE2_METHODS, "smc-lpd-adaptive")
SWEEP_CURRENTS = [0.10 + 0.02 * k for k in range(11)]  # 100..300 mA


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class Context:
    """Shared, lazily computed pieces (the valve-1 calibration is used by several experiments)."""

    def __init__(self) -> None:
        self._table: CalibrationTable | None = None
        self._runs: dict[tuple[str, str, float], RunResult] = {}

    @property
    def table(self) -> CalibrationTable:
        if self._table is None:
            self._table = calibrate(VALVE1, SWEEP_CURRENTS)
        return self._table

    def tracking(self, controller: str, temperature_C: float = 20.0, name: str = "tracking") -> RunResult:
        key = (name, controller, temperature_C)
        if key not in self._runs:
            sc = scenario(name).with_(temperature_C=temperature_C)
            self._runs[key] = run(sc, controller, table=self.table)
        return self._runs[key]


# --- Figs 8-10: fixed currents -------------------------------------------------------------------------
def _cases(cases: list[tuple[float, float]], name: str, plt: Any, out: Path) -> dict[str, Any]:
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    rows = []
    for cur, pm in cases:
        r = fixed_current(VALVE1, cur, ramp_to(pm), duration=1.0)
        dp, pw = r.steady()
        rows.append({"current_mA": round(cur / MA, 3), "pm_MPa": pm / MPA, "dp_MPa": dp / MPA, "pw_MPa": pw / MPA,
                     "settle_s": r.settle_time()})
        lab = f"{cur / MA:.0f} mA, {pm / MPA:.0f} MPa"
        axes[0].plot(r.t, r.pw / MPA, label=f"pw {lab}")
        axes[0].plot(r.t, r.pm / MPA, "k:", lw=0.8)
        axes[1].plot(r.t, r.dp / MPA, label=lab)
        axes[2].plot(r.t, r.x * 1e3, label=lab)
    axes[0].set_ylabel("pressure [MPa]")
    axes[1].set_ylabel("pressure drop [MPa]")
    axes[2].set_ylabel("spool opening [mm]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{name}: fixed coil current, master pressure ramp (valve 1)")
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=110)
    plt.close(fig)
    return {"experiment": name, "cases": rows}


def fig8(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    d = _cases([(0.150, 3 * MPA), (0.180, 3 * MPA), (0.210, 3 * MPA)], "fig8", plt, out)
    cur = np.array([c["current_mA"] for c in d["cases"]])
    dp = np.array([c["dp_MPa"] for c in d["cases"]])
    d["slope_mA_per_MPa"] = float(np.polyfit(dp, cur, 1)[0])
    d["paper"] = {"dp_MPa": {"150": 1.39, "210": 2.77}, "slope_mA_per_MPa": 43.5}
    return d


def fig9(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    return _cases([(0.150, 1 * MPA), (0.150, 2 * MPA), (0.150, 3 * MPA)], "fig9", plt, out)


def fig10(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    return _cases([(0.150, 3 * MPA), (0.150, 2 * MPA), (0.180, 3 * MPA)], "fig10", plt, out)


# --- Fig 11: parameter sensitivity -----------------------------------------------------------------------
FIG11_PANELS = {
    "cone_angle_deg": ("cone112", "cone114", "cone116"),
    "spring_N_per_m": ("spring330", "spring340", "spring350"),
    "sphere_mm": ("sphere1.488", "sphere1.588", "sphere1.688"),
}
FIG11_VALUES = {"cone_angle_deg": (112, 114, 116), "spring_N_per_m": (330, 340, 350),
                "sphere_mm": (1.488, 1.588, 1.688)}


def fig11(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    fig, axes = plt.subplots(1, 3, figsize=(12, 4), sharey=True)
    panels: dict[str, list[dict[str, Any]]] = {}
    for ax, (panel, presets) in zip(axes, FIG11_PANELS.items()):
        rows: list[dict[str, Any]] = []
        for value, preset in zip(FIG11_VALUES[panel], presets):
            r = fixed_current(valve_preset(preset), 0.150, ramp_to(3 * MPA), duration=1.0)
            dp, pw = r.steady()
            rows.append({"value": value, "preset": preset, "dp_MPa": dp / MPA, "pw_MPa": pw / MPA,
                         "settle_s": r.settle_time()})
            ax.plot(r.t, r.dp / MPA, label=f"{value}")
        panels[panel] = rows
        ax.set_title(panel)
        ax.set_xlabel("time [s]")
        ax.grid(True, alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("pressure drop [MPa] at 150 mA, pm 3 MPa")
    fig.tight_layout()
    fig.savefig(out / "fig11.png", dpi=110)
    plt.close(fig)
    return {"experiment": "fig11", "current_mA": 150.0, "pm_MPa": 3.0, "panels": panels}


# --- Figs 7, 12, 14: current sweeps ----------------------------------------------------------------------
def _sweep_plot(lines: dict[str, tuple[list[float], list[float]]], name: str, title: str, plt: Any,
                out: Path, theory: tuple[list[float], list[float]] | None = None) -> None:
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for lab, (cur, dp) in lines.items():
        ax.plot(np.array(cur) / MA, np.array(dp) / MPA, "o-", ms=4, label=lab)
    if theory:
        ax.plot(np.array(theory[0]) / MA, np.array(theory[1]) / MPA, "k--", label="eq (21)")
    ax.set_xlabel("coil current [mA]")
    ax.set_ylabel("pressure drop [MPa]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=110)
    plt.close(fig)


def _line(cur: list[float], dp: list[float]) -> dict[str, float]:
    sel = [k for k, d in enumerate(dp) if d > 0.05 * MPA and d < 5.5 * MPA]
    slope, off = np.polyfit([dp[k] / MPA for k in sel], [cur[k] / MA for k in sel], 1)
    return {"slope_mA_per_MPa": float(slope), "offset_mA": float(off)}


def fig7(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    t = ctx.table
    theory = [max(0.0, VALVE1.critical_drop(i)) for i in SWEEP_CURRENTS]
    _sweep_plot({"simulated rig (sensors)": (list(t.currents), list(t.drops))}, "fig7",
                "Fig 7: calibration of valve 1", plt, out, (SWEEP_CURRENTS, theory))
    return {
        "experiment": "fig7",
        "points": [{"current_mA": i / MA, "dp_MPa": d / MPA} for i, d in zip(t.currents, t.drops)],
        "fit": {"slope_mA_per_MPa": t.slope_mA_per_MPa, "offset_mA": t.offset / MA},
        "eq21": {"slope_mA_per_MPa": VALVE1.A_static / VALVE1.Ki * 1e9,
                 "offset_mA": VALVE1.preload_force / VALVE1.Ki / MA},
    }


def fig12(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    lines, rows = {}, []
    for lab, T in TEMPERATURE_PRESETS.items():
        dp = sweep(VALVE1, SWEEP_CURRENTS, temperature_C=T)
        lines[lab] = (SWEEP_CURRENTS, dp)
        rows.append({"temperature_C": T, "dp_MPa": [d / MPA for d in dp], **_line(SWEEP_CURRENTS, dp)})
    _sweep_plot(lines, "fig12", "Fig 12: pressure-drop line vs ambient temperature", plt, out)
    return {"experiment": "fig12", "currents_mA": [i / MA for i in SWEEP_CURRENTS], "temperatures": rows}


def fig14(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    lines, rows = {}, []
    for name in ("valve1", "valve2", "valve3"):
        dp = sweep(valve_preset(name), SWEEP_CURRENTS)
        lines[name] = (SWEEP_CURRENTS, dp)
        rows.append({"valve": name, "dp_MPa": [d / MPA for d in dp], **_line(SWEEP_CURRENTS, dp)})
    _sweep_plot(lines, "fig14", "Fig 14: the three valves", plt, out)
    return {"experiment": "fig14", "currents_mA": [i / MA for i in SWEEP_CURRENTS], "valves": rows}


# --- Figs 15, 16 and Table 2: closed-loop tracking -----------------------------------------------------------
def _tracking_plot(runs: dict[str, RunResult], name: str, title: str, plt: Any, out: Path) -> None:
    fig, axes = plt.subplots(2, len(runs), figsize=(4.5 * len(runs), 6), sharex=True, squeeze=False)
    for col, (lab, r) in enumerate(runs.items()):
        ax, axi = axes[0][col], axes[1][col]
        ax.plot(r.t, r.ref[0] / MPA, "k--", lw=1, label="reference")
        ax.plot(r.t, r.pm / MPA, "k:", lw=0.8, label="master")
        for ch in range(r.channels):
            ax.plot(r.t, r.pw_meas[ch] / MPA, lw=0.8, label=f"channel {ch + 1}")
            axi.plot(r.t, r.i[ch] / MA, lw=0.8, label=f"channel {ch + 1}")
        ax.set_title(f"{lab}: RMSE {r.rmse() / MPA * 1e3:.1f} kPa")
        ax.set_ylabel("pressure [MPa]")
        axi.set_ylabel("coil current [mA]")
        axi.set_xlabel("time [s]")
        for a in (ax, axi):
            a.grid(True, alpha=0.3)
            a.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=110)
    plt.close(fig)


def fig15(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    runs = {c: ctx.tracking(c) for c in ("ol-lpd", "smc", "smc-lpd")}
    _tracking_plot(runs, "fig15", "Fig 15: tracking with valves 1, 2, 3", plt, out)
    return {"experiment": "fig15", "runs": [
        {"method": c, "rmse_MPa_by_channel": [v / MPA for v in r.rmse_by_channel()],
         "mean_current_mA_by_channel": [float(np.mean(r.i[ch]) / MA) for ch in range(r.channels)]}
        for c, r in runs.items()]}


def fig16(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    runs = {f"{T:+.0f} C": ctx.tracking("smc-lpd", T, "tracking-1ch") for T in (24.0, 13.0, 3.0)}
    _tracking_plot(runs, "fig16", "Fig 16: SMC-LPD on valve 1 at three temperatures", plt, out)
    return {"experiment": "fig16", "runs": [
        {"temperature_C": T, "rmse_MPa": r.rmse() / MPA, "mean_current_mA": float(np.mean(r.i[0]) / MA),
         "mean_command_mA": float(np.mean(r.i_cmd[0]) / MA)}
        for T, r in zip((24.0, 13.0, 3.0), runs.values())]}


def table2(ctx: Context, plt: Any, out: Path) -> dict[str, Any]:
    runs = {m: ctx.tracking(m) for m in TABLE2_ROWS}
    pwm = runs["pwm"].rmse()
    rows: list[dict[str, Any]] = []
    from hil.run.lockstep import can_tracking

    sc = scenario("tracking")
    for m, r in runs.items():
        # the same scenario through the CAN nodes in lockstep, classic DBC and the CAN FD variant
        can = can_tracking(sc, m, table=ctx.table)
        fd = can_tracking(sc, m, table=ctx.table, dbc="fd")
        rows.append({"method": m, "rmse_MPa": r.rmse() / MPA,
                     "rmse_MPa_by_channel": [v / MPA for v in r.rmse_by_channel()],
                     "improvement_vs_pwm": 1.0 - r.rmse() / pwm, "paper_rmse_MPa": PAPER_TABLE2.get(m),
                     "rmse_MPa_1kHz": r.rmse(rate="tick") / MPA,
                     "rmse_true_MPa": r.rmse(measured=False) / MPA,
                     "rmse_MPa_can": can["rmse_MPa_can"], "rmse_true_MPa_can": can["rmse_true_MPa_can"],
                     "rmse_MPa_frames_can": can["rmse_MPa_frames"],
                     "rmse_MPa_can_fd": fd["rmse_MPa_can"], "rmse_true_MPa_can_fd": fd["rmse_true_MPa_can"],
                     "rmse_MPa_frames_can_fd": fd["rmse_MPa_frames"],
                     **({"identified_lines_can_fd": [
                         {"slope_mA_per_MPa": c["id_slope_mA_MPa"], "offset_mA": c["id_offset_mA"],
                          "samples": int(c["id_samples"])} for c in fd["components"]]}
                        if m == "smc-lpd-adaptive" else {})})
    printed = ctx.tracking("smc-lpd-printed")
    extra = [{"method": "smc-lpd-printed", "rmse_MPa": printed.rmse() / MPA,
              "rmse_MPa_by_channel": [v / MPA for v in printed.rmse_by_channel()],
              "improvement_vs_pwm": 1.0 - printed.rmse() / pwm}]
    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["rmse_MPa"] * 1e3 for r in rows], 0.4, label="this project")
    ax.bar(x + 0.2, [(r["paper_rmse_MPa"] or 0.0) * 1e3 for r in rows], 0.4, label="paper (none for the adaptive law)")
    ax.set_xticks(x, [r["method"] for r in rows])
    ax.set_ylabel("RMSE [kPa]")
    ax.legend()
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "table2.png", dpi=110)
    plt.close(fig)
    return {"experiment": "table2", "scenario": "tracking", "seed": 0, "rate_Hz": 100, "rows": rows,
            "variants": extra}


#: From eq (29) as printed to the default smc-lpd, one change at a time (docs/model.md, "Eq (29)").
ABLATION_STEPS: list[tuple[str, str, dict[str, float]]] = [
    ("eq (29) as printed (lambda 3, k 0.1)", "smc-lpd-printed", {}),
    ("derivative bracket sign corrected", "smc-lpd",
     {"lam": 3.0, "k": 0.1, "d_gain": 1.0, "ff_ref": 0.0, "rise_thr_MPa": float("inf"), "rise_window": 1.0,
      "lead_s": 0.0}),
    ("derivative bracket dropped", "smc-lpd",
     {"lam": 3.0, "k": 0.1, "d_gain": 0.0, "ff_ref": 0.0, "rise_thr_MPa": float("inf"), "rise_window": 1.0,
      "lead_s": 0.0}),
    ("+ conditional integration (one-way valve)", "smc-lpd", {"lam": 3.0, "k": 0.1, "ff_ref": 0.0, "lead_s": 0.0}),
    ("+ equivalent control on the wanted drop pm - pref", "smc-lpd", {"lam": 3.0, "k": 0.1, "lead_s": 0.0}),
    ("+ the wanted drop 1.5 periods ahead", "smc-lpd", {"lam": 3.0, "k": 0.1}),
    ("+ gains k 0.02, lambda 200 (the default smc-lpd)", "smc-lpd", {}),
]


def ablation(ctx: Context, plt: Any, out: Path, seeds: int = 4) -> dict[str, Any]:
    steps: list[dict[str, Any]] = []
    for label, controller, params in ABLATION_STEPS:
        vals = [run(scenario("tracking").with_(seed=s), controller, table=ctx.table, params=params).rmse() / MPA
                for s in range(seeds)]
        steps.append({"step": label, "controller": controller, "params": params,
                      "rmse_MPa_mean": float(np.mean(vals)), "rmse_MPa_seed0": vals[0], "rmse_MPa_seeds": vals})
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.barh([s["step"] for s in steps][::-1], [s["rmse_MPa_mean"] * 1e3 for s in steps][::-1])
    ax.set_xscale("log")
    ax.set_xlabel(f"mean tracking RMSE over {seeds} seeds [kPa]")
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=110)
    plt.close(fig)
    return {"experiment": "ablation", "scenario": "tracking", "seeds": seeds,
            "steps": [{**s, "params": {k: (None if v == float("inf") else v) for k, v in s["params"].items()}}
                      for s in steps]}


#: run only when named: not part of the paper
EXTRA_EXPERIMENTS: dict[str, Callable[[Context, Any, Path], dict[str, Any]]] = {"ablation": ablation}


EXPERIMENTS: dict[str, Callable[[Context, Any, Path], dict[str, Any]]] = {
    "fig7": fig7, "fig8": fig8, "fig9": fig9, "fig10": fig10, "fig11": fig11, "fig12": fig12,
    "fig14": fig14, "fig15": fig15, "fig16": fig16, "table2": table2,
}


def summary_line(data: dict[str, Any]) -> str:
    name = data["experiment"]
    if name in ("fig8", "fig9", "fig10"):
        cases = ", ".join(f"{c['current_mA']:.0f} mA/{c['pm_MPa']:.0f} MPa -> dp {c['dp_MPa']:.3f}"
                          for c in data["cases"])
        extra = f"; slope {data['slope_mA_per_MPa']:.1f} mA/MPa" if "slope_mA_per_MPa" in data else ""
        return f"{name}: {cases}{extra}"
    if name == "fig7":
        return (f"fig7: fitted {data['fit']['slope_mA_per_MPa']:.1f} mA/MPa + {data['fit']['offset_mA']:.1f} mA "
                f"(eq 21: {data['eq21']['slope_mA_per_MPa']:.1f} + {data['eq21']['offset_mA']:.1f})")
    if name == "fig11":
        return "fig11: " + "; ".join(f"{p}: " + ", ".join(f"{r['value']}->{r['dp_MPa']:.3f}" for r in rows)
                                     for p, rows in data["panels"].items())
    if name in ("fig12", "fig14"):
        key = "temperatures" if name == "fig12" else "valves"
        lab = "temperature_C" if name == "fig12" else "valve"
        return f"{name}: " + ", ".join(f"{r[lab]}: {r['slope_mA_per_MPa']:.1f} mA/MPa + {r['offset_mA']:.1f}"
                                       for r in data[key])
    if name == "fig15":
        return "fig15: " + ", ".join(f"{r['method']} " + "/".join(f"{v * 1e3:.1f}" for v in r["rmse_MPa_by_channel"])
                                     + " kPa" for r in data["runs"])
    if name == "fig16":
        return "fig16: " + ", ".join(f"{r['temperature_C']:+.0f} C: {r['rmse_MPa'] * 1e3:.1f} kPa, "
                                     f"command {r['mean_command_mA']:.1f} mA" for r in data["runs"])
    if name == "ablation":
        return "ablation (mean RMSE over seeds, MPa):\n" + "\n".join(
            f"  {r['step']:<58} {r['rmse_MPa_mean']:.4f}  (seed 0: {r['rmse_MPa_seed0']:.4f})" for r in data["steps"])
    return name


def table2_text(data: dict[str, Any]) -> str:
    lines = [f"{'method':<18}{'RMSE [MPa]':>10}{'vs PWM':>9}{'paper':>12}{'paper vs PWM':>14}   by channel"]
    ppwm = PAPER_TABLE2["pwm"]
    for r in data["rows"]:
        p = r["paper_rmse_MPa"]
        paper = f"{p:>12.3e}{(1 - p / ppwm) * 100:>13.1f}%" if p is not None else f"{'-':>12}{'-':>14}"
        lines.append(f"{r['method']:<18}{r['rmse_MPa']:>10.3e}{r['improvement_vs_pwm'] * 100:>8.1f}%{paper}   "
                     + ", ".join(f"{v:.4f}" for v in r["rmse_MPa_by_channel"]))
    for r in data.get("variants", []):
        lines.append(f"{r['method']:<18}{r['rmse_MPa']:>10.3e}{r['improvement_vs_pwm'] * 100:>8.1f}%{'':>12}{'':>14}"
                     "   " + ", ".join(f"{v:.4f}" for v in r["rmse_MPa_by_channel"]))
    lines.append("through the CAN nodes (lockstep, sensor zeros learnt at the standstill; the ECU's measurement / "
                 "the frames alone / true pressure) [MPa]:")
    lines.append(f"{'method':<18}{'no CAN true':>12}{'classic':>11}{'frames':>11}{'true':>11}{'CAN FD':>11}"
                 f"{'frames':>11}{'true':>11}")
    for r in data["rows"]:
        lines.append(f"{r['method']:<18}{r['rmse_true_MPa']:>12.3e}{r['rmse_MPa_can']:>11.3e}"
                     f"{r['rmse_MPa_frames_can']:>11.3e}{r['rmse_true_MPa_can']:>11.3e}{r['rmse_MPa_can_fd']:>11.3e}"
                     f"{r['rmse_MPa_frames_can_fd']:>11.3e}{r['rmse_true_MPa_can_fd']:>11.3e}")
    for r in data["rows"]:
        for ch, line in enumerate(r.get("identified_lines_can_fd", [])):
            lines.append(f"{r['method']} channel {ch + 1}: identified {line['slope_mA_per_MPa']:.2f} mA/MPa + "
                         f"{line['offset_mA']:.2f} mA from {line['samples']} samples (CAN FD run)")
    return "\n".join(lines)


def run_experiments(names: list[str], out: Path | str, progress: bool = True) -> dict[str, dict[str, Any]]:
    """Run the named experiments into ``out`` (checked first: a bad --out is a one-line ConfigError)."""
    from tqdm import tqdm

    known = {**EXPERIMENTS, **EXTRA_EXPERIMENTS}
    unknown = [n for n in names if n not in known]
    if unknown:
        named = ", ".join(repr(u) for u in unknown)
        raise ConfigError(f"unknown experiment(s) {named}; known: {', '.join(known)}")
    from hil.files import out_dir

    out = out_dir(out)
    plt = _plt()
    ctx = Context()
    results: dict[str, dict[str, Any]] = {}
    bar = tqdm(names, desc="hil paper", unit="exp", disable=not progress)
    for name in bar:
        bar.set_postfix_str(name)
        data = known[name](ctx, plt, out)
        (out / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
        results[name] = data
    return results


