"""``curate logs info|metrics|replay|analyze|recover|render|serve LOG...``.

LOG arguments are MCAP files or folders (searched recursively for ``*.mcap``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from curate.errors import CurateError

log = logging.getLogger(__name__)

def configure_logs(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="logs_command", metavar="ACTION", required=True)

    q = sub.add_parser("info", help="channels, message counts, metadata and result of each log")
    q.add_argument("logs", nargs="+", metavar="LOG")

    q = sub.add_parser("metrics", help="recompute the evaluation table from the logs alone")
    q.add_argument("logs", nargs="+", metavar="LOG")
    q.add_argument("--out", default=None, help="write the table JSON (same shape as `curate eval --out`), "
                   "with .md and .png beside it")

    q = sub.add_parser("replay", help="re-simulate the logged actions; exit 1 if a trajectory differs")
    q.add_argument("logs", nargs="+", metavar="LOG")
    q.add_argument("--manifest", default=None, help="manifest to load objects from (default: the one logged)")
    q.add_argument("--position-tol-mm", type=float, default=0.1, help="object position tolerance (default: 0.1)")
    q.add_argument("--rotation-tol-deg", type=float, default=0.1, help="object rotation tolerance (default: 0.1)")

    q = sub.add_parser("analyze", help="object rotation and xy shift per dataset, and time-series plots")
    q.add_argument("logs", nargs="+", metavar="LOG")
    q.add_argument("--out", default=None, help="write the analysis as JSON")
    q.add_argument("--plots", default=None, help="folder for one PNG per episode (default: none)")

    q = sub.add_parser("render", help="draw the logged episodes into an animated GIF (PyBullet TinyRenderer)")
    q.add_argument("logs", nargs="+", metavar="LOG", help="episode logs or folders, shown in the order given "
                   "(a folder's logs in name order, that is episode order)")
    q.add_argument("--out", required=True, help="the GIF to write")
    q.add_argument("--fps", type=float, default=20.0, help="GIF frames per second (default: 20, real time for "
                   "logs written at the default --log-hz 20)")
    q.add_argument("--size", default="320x240", help="WxH of one episode's picture (default: 320x240)")
    q.add_argument("--every", type=int, default=1, help="keep every N-th logged frame; the last is always "
                   "kept (default: 1)")
    q.add_argument("--manifest", default=None, help="manifest to load objects from (default: the one logged)")
    q.add_argument("--layout", choices=("sequence", "tiles"), default="sequence",
                   help="several logs one after another (default) or side by side on one clock")
    q.add_argument("--columns", type=int, default=None, help="tiles per row (default: all in one row, up to 4)")
    q.add_argument("--camera", choices=("follow", "fixed"), default="follow",
                   help="follow: close view riding with the gripper (default); fixed: ground to 35 cm")
    q.add_argument("--shadows", action="store_true", help="cast shadows (about 1.5-2x the render time)")
    q.add_argument("--pause", type=float, default=1.0, help="seconds each episode's result stays up (default: 1)")
    q.add_argument("--hand-camera", choices=("depth", "rgb", "both"), default=None,
                   help="put the logged in-hand camera (depth as a colour map, rgb, or both stacked) beside "
                   "each picture; the log must carry it (a student env, or curate eval --log-camera)")

    q = sub.add_parser("serve", help="play the logs to the Foxglove app over a WebSocket (Foxglove SDK server)")
    q.add_argument("logs", nargs="+", metavar="LOG", help="episode logs or folders, played in the order given")
    q.add_argument("--port", type=int, default=8765, help="TCP port (default: 8765, Foxglove's default; 0 picks a free one)")
    q.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1; 0.0.0.0 for other machines)")
    q.add_argument("--speed", type=float, default=1.0, help="playback speed, sim seconds per second (default: 1)")
    q.add_argument("--loop", action="store_true", help="play the logs again and again")
    q.add_argument("--once", action="store_true", help="exit after playing instead of holding the last frame until Ctrl-C")

    q = sub.add_parser("recover", help="rewrite a truncated MCAP into a valid indexed file")
    q.add_argument("logs", nargs=1, metavar="LOG")
    q.add_argument("--out", required=True, help="path of the repaired file")


def _info(path: Path) -> str:
    from mcap.reader import make_reader

    from curate.episodes.reader import LogError, read_metadata

    with open(path, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception as e:  # the mcap reader raises several types for a cut-off file
            # Its message (a record "length" read from the middle of a chunk) means nothing to
            # a user; the fix does. It stays in the debug log.
            log.debug("%s: mcap reader: %s: %s", path, type(e).__name__, e)
            raise LogError(f"{path}: not a complete MCAP (cut off, as by a crash); "
                           f"run `curate logs recover {path} --out FIXED.mcap`") from None
    if summary is None or summary.statistics is None:
        raise LogError(f"{path}: MCAP has no summary section")
    st = summary.statistics
    meta = read_metadata(path)
    lines = [f"{path}  ({path.stat().st_size / 1024:.1f} KiB, {st.chunk_count} chunks, "
             f"{st.message_count} messages, {(st.message_end_time - st.message_start_time) / 1e9:.3f} s sim time)"]
    lines.append("  " + ", ".join(f"{k}={meta[k]}" for k in ("policy", "object_id", "episode", "seed", "split", "manifest") if k in meta))
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        lines.append(f"  {ch.topic:<34}{st.channel_message_counts.get(cid, 0):>6}  {schema.name if schema else '-'}")
    lines.append(f"  attachments: {', '.join(a.name for a in summary.attachment_indexes) or 'none'}")
    lines.append(f"  result: {_result(path)}")
    return "\n".join(lines)


def _result(path: Path) -> str:
    """The episode's result as ``logs info`` prints it: the log's ``/episode/result`` record;
    for a log without one (written before it existed, or by hand), the result recomputed from
    its last step; else why there is none."""
    from curate.episodes.reader import LogError, iter_messages, read_episode

    recorded = [msg for *_, msg in iter_messages(path, ["/episode/result"])]
    if recorded:
        return format_result(recorded[-1])
    try:
        return format_result(read_episode(path, ["/info", "/reward"]).result()) + " (from the last step)"
    except LogError:
        return "none (the episode has no terminal step: cut off?)"


def format_result(r: dict[str, Any]) -> str:
    """One line for an episode result record (``curate.episodes.results.episode_result``):
    success or failure and its mode, Q1, T = T_grasp + T_lift (the table's T), steps, return."""
    outcome = "success" if r.get("success") else "failure"
    if r.get("mode"):
        outcome += f" ({r['mode']})"
    tg, tl = float(r.get("T_grasp", 0.0)), float(r.get("T_lift", 0.0))
    return (f"{outcome}, Q1 {float(r.get('Q1', 0.0)):.3f}, T {tg + tl:.2f} s "
            f"(grasp {tg:.2f} + lift {tl:.2f}), {r.get('steps', '?')} steps, "
            f"return {float(r.get('return', 0.0)):.1f}")


def run_logs(args: argparse.Namespace) -> int:
    from curate.episodes.reader import expand_logs

    cmd = args.logs_command
    if cmd == "recover":
        from curate.episodes.recover import recover

        rep = recover(args.logs[0], args.out)
        state = "complete (nothing lost)" if rep.complete else f"truncated: {rep.error}"
        print(f"{args.logs[0]}: {state}; wrote {args.out} with {rep.messages} messages on "
              f"{rep.channels} channels, {rep.attachments} attachments, {rep.metadata} metadata records")
        return 0
    paths = expand_logs(args.logs)
    if cmd == "info":
        for p in paths:
            print(_info(p))
        return 0
    if cmd == "metrics":
        from curate.episodes.reader import results_from_logs
        from curate.evaluation.metrics import ci_width_line, make_table, to_text, write_table

        results, run = results_from_logs(paths)
        table = make_table(results, policy=run.get("policy", ""), manifest=run.get("manifest", ""),
                           split=run.get("split", ""), seed=run.get("run_seed"))
        print(to_text(table))
        print(ci_width_line(table))
        if args.out:
            written = write_table(table, Path(args.out))
            print("wrote " + ", ".join(map(str, written)))
        return 0
    if cmd == "replay":
        from curate.episodes.replay import format_report, replay

        bad = 0
        for p in paths:
            r = replay(p, args.manifest, args.position_tol_mm / 1000.0, args.rotation_tol_deg)
            print(format_report(r))
            bad += not r.matches
        if bad:
            print(f"{bad} of {len(paths)} replays differ", file=sys.stderr)
        return 1 if bad else 0
    if cmd == "analyze":
        import orjson

        from curate.episodes.analyze import analyze, format_analysis

        a: dict[str, Any] = analyze(paths, Path(args.plots) if args.plots else None)
        print(format_analysis(a))
        if args.out:
            out = Path(args.out)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(orjson.dumps(a, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n")
            print(f"wrote {out}")
        if args.plots:
            print(f"plots in {args.plots}")
        return 0
    if cmd == "serve":
        from curate.episodes.render import ordered_logs
        from curate.episodes.serve import serve

        def ready(port: int, url: str | None) -> None:
            print(f"serving {len(paths)} log(s) on ws://{args.host}:{port}; playback starts when a client "
                  f"subscribes (Foxglove: Open connection -> Foxglove WebSocket)" + (f"\n  {url}" if url else ""), flush=True)

        rep = serve(ordered_logs(args.logs), host=args.host, port=args.port, speed=args.speed,
                    loop=args.loop, once=args.once, on_ready=ready)
        print(f"sent {rep.messages} messages from {rep.logs} log(s)")
        return 0
    if cmd == "render":
        from curate.episodes.render import format_report as format_render
        from curate.episodes.render import ordered_logs, parse_size, render_logs

        # The order given, not the sorted union: a figure's episodes play in the order asked.
        rep = render_logs(ordered_logs(args.logs), args.out, fps=args.fps, size=parse_size(args.size), every=args.every,
                          manifest=args.manifest, layout=args.layout, columns=args.columns,
                          camera=args.camera, shadows=args.shadows, pause_s=args.pause,
                          hand_camera=getattr(args, "hand_camera", None))
        print(format_render(rep))
        return 0
    raise CurateError(f"unknown logs action {cmd!r}")
