"""The Foxglove layout for a cavepi dive record or live view, built with the Foxglove SDK's own
layout types (PyPI `foxglove-sdk`, `foxglove.layouts`), so that every panel and setting is one
the SDK knows. Writes the layout as JSON: `docs/foxglove-layout.json` is this script's output.

Usage: python scripts/foxglove_layout.py [OUT.json]   (default: print it)

Panels:
- the down camera with the perception's overlay (`/map/markers`, ImageMarker annotations);
- a 3D view of the camera's true track and the guide line (`/truth/camera_path`,
  `/map/caveline`: nav_msgs/Path in the ENU frame `map`; the twin's records only);
- plots of the planner's heading error psi (`/angle`), the depth (`/depth_m`) and the true
  tracking error (`/truth/tracking_error_cm`, the twin's);
- the autopilot's phase over time (`/phase`).
"""

import sys

import foxglove.layouts as fl


def layout() -> fl.Layout:
    camera = fl.ImagePanel(
        title="Down camera: mask samples (green), fitted segments (yellow)",
        config=fl.ImageConfig(
            image_mode=fl.ImageModeConfig(
                image_topic="/down_camera/image_raw/compressed",
                annotations={"/map/markers": fl.ImageAnnotationSettings(visible=True)},
            ),
        ),
    )
    three_d = fl.ThreeDeePanel(
        title="Track (blue) and line (yellow), ENU, m (twin)",
        config=fl.ThreeDeeConfig(
            follow_tf="map",
            topics={
                "/truth/camera_path": fl.BaseRendererPosesTopicSettings(
                    visible=True, type="line", line_width=0.02, gradient=("#1565c0", "#1565c0")
                ),
                "/map/caveline": fl.BaseRendererPosesTopicSettings(
                    visible=True, type="line", line_width=0.015, gradient=("#fbc02d", "#fbc02d")
                ),
            },
        ),
    )

    def plot(title, value, label, unit):
        return fl.PlotPanel(
            title=title,
            config=fl.PlotConfig(
                paths=[fl.PlotSeries(value=value, label=label, enabled=True)],
                show_legend=True,
                y_axis_label=unit,
            ),
        )

    plots = [
        plot("Heading error psi (planner)", "/angle.data", "psi", "deg"),
        plot("Depth (autopilot)", "/depth_m.data", "depth", "m"),
        plot("Tracking error (twin truth)", "/truth/tracking_error_cm.data", "tracking error", "cm"),
    ]
    phase = fl.StateTransitionsPanel(
        title="Autopilot phase",
        config=fl.StateTransitionsConfig(paths=[fl.StateTransitionsSeries(value="/phase.data", label="phase")]),
    )
    left = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(proportion=3, content=camera), fl.SplitItem(proportion=2, content=three_d)],
    )
    right = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(content=p) for p in plots] + [fl.SplitItem(content=phase)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row", items=[fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)]
        )
    )


if __name__ == "__main__":
    import json

    text = json.dumps(json.loads(layout().to_json()), indent=2, sort_keys=True) + "\n"
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
