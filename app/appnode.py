"""The common part of the application's nodes: a ``semslam.ipc.node.Node`` built from a spec."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from semslam.ipc.endpoints import Endpoints
from semslam.ipc.node import Node
from semslam_app.entry import ProcessSpec, load_spec_config


class AppNode(Node):
    """A node with the run's typed config (``cfg``), run folder (``run_dir``) and a stderr logger."""

    def __init__(self, spec: ProcessSpec) -> None:
        self.spec = spec
        self.cfg = load_spec_config(spec)
        super().__init__(spec.role, Endpoints.from_dict(spec.endpoints), self.cfg.transport)
        self.run_dir = Path(spec.run_dir)
        self.log = logging.getLogger(f"semslam.{spec.role}")
        # what the orchestrator read from the dataset once: children need not open it again
        from semslam.geometry import Intrinsics

        self.intrinsics = Intrinsics.from_dict(spec.extra["intrinsics"])
        self.fps = float(spec.extra.get("fps", 30.0))
        self.class_names = spec.extra.get("class_names")
        if not logging.getLogger().handlers:
            logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(name)s: %(message)s")

    def make_palette(self):
        """The run's semantic palette (``semslam_app.labels.run_palette``: the same in every process)."""
        from semslam_app.labels import run_palette

        return run_palette(self, self.cfg.semantics)

    def say(self, message: str) -> None:
        """One line on stderr, prefixed with the role (the orchestrator's terminal shows it)."""
        print(f"[{self.role}] {message}", file=sys.stderr, flush=True)
