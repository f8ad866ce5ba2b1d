"""The long backbone run's learning curve: validation AMOTA and recall against backbone steps, over all its runs
and milestones, drawn from a JSON list of points (artifacts/long_run_curve.json is the shipped model's):

    python scripts/plot_long_run.py artifacts/long_run_curve.json artifacts/learning_curve_long_run.png
    python scripts/plot_long_run.py CURVE.json PNG --add SCORES.json --series "restart, single-frame" \
        --offset 24750 --setting 0.4/0.35/6/160 [--at STEPS]

A point is {"series", "backbone_steps", "amota", "recall", "ids"}. `--add` first appends the rows of a
scripts/score_checkpoints.py output at one tracker setting, each at its checkpoint's step + --offset (or at
--at, for a milestone whose stage-3 step is not a backbone step), and rewrites CURVE.json. A series whose name
starts with "milestone" is drawn as stars, "cooldown" as triangles, any other as a line."""

from __future__ import annotations

import json
from pathlib import Path

import click

from runtime.cli.options import PATH, parse_thresholds, user_errors
from runtime.core.atomic_io import atomic_path, check_output, write_json_atomic
from runtime.core.errors import InputError

KEYS = ("series", "backbone_steps", "amota", "recall", "ids")


def read_points(path: str | Path) -> list[dict]:
    try:
        points = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, "points", f"not a readable JSON list ({e.__class__.__name__})") from None
    if not isinstance(points, list):
        raise InputError(path, "points", "must be a JSON list")
    for i, p in enumerate(points):
        if not isinstance(p, dict) or set(p) != set(KEYS):
            raise InputError(path, f"points[{i}]", f"must have exactly the keys {', '.join(KEYS)}")
        if not isinstance(p["series"], str) or not isinstance(p["backbone_steps"], int) or not all(
                isinstance(p[k], (int, float)) and not isinstance(p[k], bool) for k in ("amota", "recall", "ids")):
            raise InputError(path, f"points[{i}]", "series is text, backbone_steps an integer, the rest numbers")
    return points


def score_points(path: str | Path, series: str, offset: int, setting: tuple[float, ...], at: int | None) -> list[dict]:
    """The rows of a score_checkpoints.py JSON at `setting` (birth, keep, nms_radius, score_range_scale)."""
    try:
        rows = json.loads(Path(path).read_text())
        chosen = [r for r in rows if (r["birth"], r["keep"], r["nms_radius"], r["score_range_scale"]) == setting]
        points = [{"series": series, "backbone_steps": (at if at is not None else r["step"] + offset),
                   "amota": r["amota"], "recall": r["recall"], "ids": r["ids"]} for r in chosen]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, TypeError, KeyError) as e:
        raise InputError(path, "rows", f"not a score_checkpoints.py output ({e.__class__.__name__})") from None
    if not points:
        raise InputError(path, "rows", f"no row at the setting {'/'.join(f'{v:g}' for v in setting)}")
    return points


def draw(points: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for name in dict.fromkeys(p["series"] for p in points):
        pts = sorted((p for p in points if p["series"] == name), key=lambda p: p["backbone_steps"])
        style = ({"marker": "*", "markersize": 13, "linestyle": "none"} if name.startswith("milestone") else
                 {"marker": "^", "markersize": 8, "linestyle": "none"} if name.startswith("cooldown") else
                 {"marker": "o", "markersize": 4})
        for ax, key in zip(axes, ("amota", "recall")):
            ax.plot([p["backbone_steps"] for p in pts], [p[key] for p in pts], label=name, **style)
    for ax, key in zip(axes, ("validation AMOTA", "validation recall")):
        ax.set_xlabel("backbone steps of the long run")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out, ".png", field="PNG") as tmp:
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig)


@click.command()
@click.argument("curve", type=PATH)
@click.argument("png", type=PATH)
@click.option("--add", "scores", default=None, type=PATH, help="A score_checkpoints.py JSON whose rows to append.")
@click.option("--series", default=None, help="With --add: the series the rows belong to.")
@click.option("--offset", default=0, show_default=True, type=int, help="With --add: backbone steps before step 0.")
@click.option("--setting", default=None, help="With --add: birth/keep/nms_radius/score_range_scale of the rows.")
@click.option("--at", default=None, type=int, help="With --add: put every row at this backbone step.")
@user_errors
def main(curve: str, png: str, scores: str | None, series: str | None, offset: int, setting: str | None,
         at: int | None):
    check_output(png, "PNG", inputs=[("CURVE", curve)])
    points = read_points(curve)
    if scores is not None:
        if not series or not setting:
            raise InputError("<command line>", "--add", "needs --series and --setting")
        if setting.count("/") != 3:
            raise InputError("<command line>", "--setting", f"must be birth/keep/nms_radius/scale, got {setting!r}")
        try:
            th = parse_thresholds(setting, "--setting")
        except click.BadParameter as e:
            raise InputError("<command line>", "--setting", e.message) from None
        points += score_points(scores, series, offset, (th.birth, th.keep, th.nms_radius, th.score_range_scale), at)
        write_json_atomic(curve, points, indent=1, field="CURVE")
    draw(points, Path(png))
    click.echo(f"wrote {png}: {len(points)} points", err=True)


if __name__ == "__main__":
    main()
