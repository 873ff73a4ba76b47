"""A top view of a recording's ``/scene`` channel, the picture Foxglove's 3D panel shows
(README, "Watch a run in Foxglove": docs/figures/foxglove-scene.png).

    python bench/scene_figure.py results/paper9.mcap --at 3.0 --out docs/figures/foxglove-scene.png

Every ``foxglove.SceneUpdate`` is decoded with the protobuf schema stored in the file (as
Foxglove decodes it), and the one ``--at`` seconds after the first is drawn: the robots'
bodies (colour: mode), heading arrows, labels and range circles, the established links
(green to red as d approaches r) and the obstacles, each from its primitive's own pose,
size and colour. Needs matplotlib and protobuf (`pip install -e '.[test]'`).
"""
from __future__ import annotations

import math
from pathlib import Path

from agent.cli import OneLineArgumentParser


def scene_updates(path: Path) -> list[tuple[int, object]]:
    """(log time ns, decoded SceneUpdate) of every message on /scene."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    found, cls = [], None
    with path.open("rb") as handle:
        for schema, channel, message in make_reader(handle).iter_messages(topics=["/scene"]):
            if cls is None:
                pool = descriptor_pool.DescriptorPool()
                for proto in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(proto)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            found.append((message.log_time, cls.FromString(message.data)))
    return found


def _rgba(color) -> tuple[float, float, float, float]:
    return (color.r, color.g, color.b, color.a)


def _yaw(q) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def draw(update, out: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, FancyArrow

    figure, axes = plt.subplots(figsize=(7.5, 6.5), dpi=120)
    axes.set_facecolor((0.93, 0.94, 0.96))
    for entity in update.entities:
        for line in entity.lines:
            points = [(p.x, p.y) for p in line.points]
            if line.type == 2:  # LineList: pairs
                colors = [_rgba(c) for c in line.colors] or [_rgba(line.color)] * len(points)
                for k in range(0, len(points) - 1, 2):
                    xs, ys = zip(points[k], points[k + 1])
                    axes.plot(xs, ys, color=colors[k], linewidth=2.2, zorder=2)
            else:  # LineLoop: a range circle
                xs, ys = zip(*(points + points[:1]))
                axes.plot(xs, ys, color=_rgba(line.color), linewidth=0.8, zorder=1)
        for cylinder in entity.cylinders:
            position = cylinder.pose.position
            axes.add_patch(Circle((position.x, position.y), cylinder.size.x / 2, color=_rgba(cylinder.color),
                                  zorder=3 if entity.id.startswith("robot/") else 1.5))
        for arrow in entity.arrows:
            position, yaw = arrow.pose.position, _yaw(arrow.pose.orientation)
            length = arrow.shaft_length + arrow.head_length
            axes.add_patch(FancyArrow(position.x, position.y, length * math.cos(yaw), length * math.sin(yaw),
                                      width=arrow.shaft_diameter, head_width=arrow.head_diameter,
                                      head_length=arrow.head_length, length_includes_head=True,
                                      color=_rgba(arrow.color), zorder=4))
        for text in entity.texts:
            axes.text(text.pose.position.x + 0.15, text.pose.position.y + 0.15, text.text, fontsize=9, zorder=5)
    axes.set_aspect("equal")
    axes.autoscale_view()
    axes.set_xlabel("x [m] (frame world)")
    axes.set_ylabel("y [m]")
    axes.set_title(title, fontsize=10)
    axes.grid(True, color="white", linewidth=0.8)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(out)
    plt.close(figure)
    return out


def main() -> int:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("--at", type=float, default=3.0, help="seconds after the first scene (default 3)")
    parser.add_argument("--out", type=Path, default=Path("docs/figures/foxglove-scene.png"))
    args = parser.parse_args()
    updates = scene_updates(args.recording)
    if not updates:
        raise SystemExit(f"{args.recording}: no /scene messages")
    first = updates[0][0]
    log_time, update = min(updates, key=lambda item: abs((item[0] - first) / 1e9 - args.at))
    title = (f"{args.recording.name}: /scene (foxglove.SceneUpdate) {((log_time - first) / 1e9):.1f} s after the first,\n"
             f"{len(update.entities)} entities, drawn from the recorded primitives")
    print(draw(update, args.out, title))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
