"""Run reports: ``report.json`` (schema: docs/pipelines.md), ``report.md`` and the
thesis-style tables printed by ``fgnav run``. Files are written atomically."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

from fgnav.atomic import write_text
from fgnav.jsonio import write_json

__all__ = ["thesis_tables", "format_pipeline_table", "format_thesis_table",
           "format_uav_table", "write_report", "render_markdown", "thesis_style_tables"]


def thesis_tables() -> dict:
    """The thesis' published numbers (``fgnav/data/thesis_tables.toml``), by table id."""
    text = resources.files("fgnav").joinpath("data/thesis_tables.toml").read_text()
    return tomllib.loads(text)


def thesis_table_for(method: str, host_visible: int) -> tuple[str, dict] | tuple[None, None]:
    """The thesis table of ``method`` ('detect' -> ch. 7, 'irwgh' -> ch. 8) for a satellite
    count, or (None, None) when the thesis has none."""
    for tid, tab in thesis_tables().items():
        if tab.get("method") == method and tab.get("host_visible") == host_visible:
            return tid, tab
    return None, None


def _f(x, nd=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def format_thesis_table(before: dict, after: dict, method: str, host_visible: int,
                        label_before: str, label_after: str) -> str:
    """Markdown table like thesis Table 7.x / 8.x: RMSE without / with processing and the
    improvement factor per ECEF axis, ours beside the thesis' published values."""
    tid, tab = thesis_table_for(method, host_visible)
    title = (f"Host RMSE, {host_visible} visible satellites: {label_before} -> {label_after}"
             + (f" (thesis Table {tid.split('_', 1)[1].replace('_', '.')})" if tid else ""))
    lines = [title, ""]
    head = "| axis | without (m) | with (m) | factor |"
    sep = "|---|---|---|---|"
    if tab:
        head += " thesis without | thesis with | thesis factor |"
        sep += "---|---|---|"
    lines += [head, sep]
    for ax in ("x", "y", "z"):
        b = before["rmse_ecef_m"][ax]
        a = after["rmse_ecef_m"][ax]
        row = f"| {ax} | {_f(b, 4)} | {_f(a, 4)} | {_f(b / a if a else float('nan'), 2)} |"
        if tab:
            row += (f" {tab['without'][ax]:.4f} | {tab['with'][ax]:.4f} |"
                    f" {tab['factor'][ax]:.2f} |")
        lines.append(row)
    b3, a3 = before["rmse_3d_m"], after["rmse_3d_m"]
    row = f"| 3D | {_f(b3, 4)} | {_f(a3, 4)} | {_f(b3 / a3 if a3 else float('nan'), 2)} |"
    if tab:
        row += " - | - | - |"
    lines.append(row)
    return "\n".join(lines)


def format_pipeline_table(rows: list[dict]) -> str:
    """Markdown table of every pipeline row: host RMSE per axis, 3D, NEES, runtime."""
    lines = [
        "| pipeline | mode | x (m) | y (m) | z (m) | E (m) | N (m) | U (m) | 3D (m) | NEES |"
        " runtime (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.get("status") == "failed":
            lines.append(f"| {r['name']} | FAILED: {r['error']} |" + " |" * 9)
            continue
        h = r["host"]
        if "rmse_ecef_m" not in h:  # no truth: the solution's own claims
            lines.append(f"| {r['name']} | {r['mode']} | not scored (no truth); claimed 3D"
                         f" 1-sigma mean {_f(h['pos_sd_3d_m_mean'])} m |" + " |" * 7
                         + f" {_f(r['runtime_s'], 1)} |")
            continue
        e, n = h["rmse_ecef_m"], h["rmse_enu_m"]
        lines.append(
            f"| {r['name']}{' (bound)' if r.get('reads_truth') else ''} | {r['mode']} |"
            f" {_f(e['x'])} | {_f(e['y'])} | {_f(e['z'])} | {_f(n['e'])} | {_f(n['n'])} |"
            f" {_f(n['u'])} | {_f(h['rmse_3d_m'])} | {_f(h['nees_pos_mean'], 2)} |"
            f" {_f(r['runtime_s'], 1)} |"
        )
    return "\n".join(lines)


def format_uav_table(rows: list[dict]) -> str:
    """Markdown table of every UAV's 3D RMSE for the pipelines that estimate the wingmen
    themselves (joint swarm graphs), beside the wingmen's own EKFs; "" when there is none."""
    rows = [r for r in rows if r.get("status") != "failed"
            and all("rmse_3d_m" in u for u in r.get("uavs") or [])]
    joint = [r for r in rows if r.get("uavs") and r["estimator"].startswith("swarm-")]
    own = next((r for r in rows if r.get("uavs") and r["estimator"] == "ekf"), None)
    if not joint:
        return ""
    n = max(len(r["uavs"]) for r in joint)
    lines = ["| pipeline | mode | " + " | ".join(["host"] + [f"w{i}" for i in range(1, n)])
             + " | wingmen mean |", "|---|---|" + "---|" * (n + 1)]

    def row(name, mode, uavs):
        by = {u["uav"]: u["rmse_3d_m"] for u in uavs}
        cells = [_f(by.get(i)) for i in range(n)]
        wing = [by[i] for i in range(1, n) if by.get(i) is not None]
        mean = sum(wing) / len(wing) if wing else None
        return f"| {name} | {mode} | " + " | ".join(cells) + f" | {_f(mean)} |"

    if own:
        lines.append(row("wingmen's own EKFs", "causal",
                         [u for u in own["uavs"] if u["uav"] > 0]))
    for r in joint:
        lines.append(row(r["name"], r["mode"], r["uavs"]))
    return "\n".join(lines)


def write_report(out_dir: Path, report: dict, markdown: str) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.md`` into ``out_dir`` (atomically each)."""
    out_dir = Path(out_dir)
    pj, pm = out_dir / "report.json", out_dir / "report.md"
    write_json(pj, report, indent=2)
    write_text(pm, markdown)
    return pj, pm


def thesis_style_tables(report: dict) -> list[str]:
    """Tables 7.x (ekf:none -> ekf:detect) and 8.x (ekf:none -> ekf:irwgh) when both ran."""
    if report.get("scenario") is None or not report.get("truth", True):
        return []
    rows = {p["name"]: p for p in report["pipelines"]
            if p.get("status") != "failed" and p["mode"] == "causal"}
    n_sat = report["scenario"]["gnss"]["host_visible"]
    out = []
    for method in ("detect", "irwgh"):
        a, b = rows.get("ekf:none"), rows.get(f"ekf:{method}")
        if a and b:
            out.append(format_thesis_table(a["host"], b["host"], method, n_sat, "ekf:none",
                                           f"ekf:{method}"))
    return out


def render_markdown(report: dict, dataset_summary: str) -> str:
    title = (f"# fgnav run: {report['scenario']['name']} (seed {report['seed']})"
             if report.get("scenario") else "# fgnav run: recorded dataset")
    lines = [
        title,
        "",
        "```",
        dataset_summary,
        "```",
        "",
        f"Host position errors at the GNSS epochs after a {report['warmup_s']:.0f} s warm-up;"
        " x/y/z are ECEF axes (the thesis' axes), E/N/U the local level at the origin."
        " NEES: mean position NEES (3 DoF, consistent = 3). Pipelines marked (bound) read the"
        " true NLOS mask." if report.get("truth", True) else
        "Host position errors: no truth was given, so the solutions are not scored; the"
        " table gives each solution's epochs and the position 1-sigma it claims.",
        "",
    ]
    if report.get("warnings"):
        lines += ["## Warnings", "", *[f"* {w}" for w in report["warnings"]], ""]
    for t in thesis_style_tables(report):
        lines += [t, ""]
    lines += ["## All pipelines", "", format_pipeline_table(report["pipelines"]), ""]
    rel = [p for p in report["pipelines"] if p.get("relative_rmse_mean_m") is not None]
    if rel:
        lines += ["## Relative navigation (host-to-wingman baselines)", "",
                  "3D RMSE (m) of the baseline vectors r_i - r_host against the true ones, same"
                  " epochs; errors common to host and wingman cancel in them.", "",
                  "| pipeline | mode | mean over wingmen | worst wingman |", "|---|---|---|---|"]
        for p in rel:
            worst = max(p["relative_rmse_m"].items(), key=lambda kv: kv[1])
            lines.append(f"| {p['name']} | {p['mode']} | {_f(p['relative_rmse_mean_m'])} |"
                         f" {_f(worst[1])} (w{worst[0]}) |")
        lines.append("")
    uav_table = format_uav_table(report["pipelines"])
    if uav_table:
        lines += ["## Every UAV (joint swarm graphs)", "",
                  "3D RMSE (m) of each UAV's own solution, same epochs as above.", "",
                  uav_table, ""]
    if "exponent_sweep" in report:
        thesis = thesis_tables()["table_6_1"]
        ref = dict(zip(thesis["exponent"], thesis["rmse_m"], strict=True))
        lines += ["## Improved RWGH weight exponent (thesis Table 6.1)", "",
                  "| exponent p | host 3D RMSE (m) | thesis RMSE (m) |", "|---|---|---|"]
        for r in report["exponent_sweep"]:
            th = ref.get(r["exponent"])
            lines.append(f"| {r['exponent']} | {r['rmse_3d_m']:.4f} |"
                         f" {'-' if th is None else f'{th:.2f}'} |")
        lines += ["", "The thesis does not say which RMSE its Table 6.1 is (3D or one axis);"
                  " ours is the host's 3D RMSE.", ""]
    det = [(p["name"], p["nlos_detection"]) for p in report["pipelines"] if "nlos_detection" in p]
    if det:
        lines += ["## NLOS detection (per sample, against the true mask)", "",
                  "| pipeline | precision | recall | mean delay (s) | missed events |",
                  "|---|---|---|---|---|"]
        for name, d in det:
            lines.append(f"| {name} | {d['precision']:.3f} | {d['recall']:.3f} |"
                         f" {d['mean_delay_s']:.2f} | {d['missed_events']}/{d['n_events']} |")
        lines += ["", "Distances fed to the filter, RMSE against the TRUE distance (m):", "",
                  "| pipeline | wingman 1 | wingman 5 | wingman 9 | all | NLOS samples |",
                  "|---|---|---|---|---|---|"]
        for p in report["pipelines"]:
            d = p.get("distance_rmse_m")
            if d:
                w = d["thesis_wingmen_1_5_9"]
                f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
                lines.append(f"| {p['name']} | {f(w.get('1'))} | {f(w.get('5'))} |"
                             f" {f(w.get('9'))} | {f(d['all'])} | {f(d['nlos_samples'])} |")
        lines.append("")
    return "\n".join(lines)
