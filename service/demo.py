"""The embedded demo: on a data directory that never held a database, a `demo` database from a small
simulated urban session, so that a first query works, with a verified pose (the place scans are kept) and a
map-free pose (the bundled scene-coordinate model `models/weights/pose-demo`, trained on this very session with
the command in docs/pose.md, since training it at first start would take minutes); the answer's best pose
(`pose_estimates.best`) is then the verified one, with the default registration confidence model's probability
that it is within 2 m and 5 deg.
Session 00 is stored; session 01 drives through the same streets and its scans make good queries
(DATA/sequences/demo/01/velodyne/*.bin)."""

from __future__ import annotations

import logging

from lidarplace.localisation.place_scans import build_keeping_scans
from lidarplace.models.encoder import DEFAULT_ENCODER, get_encoder
from lidarplace.models.learned import BUNDLED
from lidarplace.models.pose_models import attach_to_database
from lidarplace.scans.synthetic import simulate
from lidarplace.service.settings import Settings

DEMO = "demo"
WORLD, SEED, SESSIONS, FRAMES, SENSOR = "urban", 7, 2, 10, "hdl64"
POSE_MODEL = BUNDLED / "pose-demo"

log = logging.getLogger("lidarplace.service")


def is_first_start(settings: Settings) -> bool:
    """No databases folder yet: this data directory has never held a database (other files may be there)."""
    return not settings.databases_dir.exists()


def create_demo(settings: Settings) -> None:
    sequences = settings.sequences_dir / DEMO
    log.info("first start on %s: simulating the demo session and building database %r", settings.data, DEMO)
    simulate(WORLD, SEED, SESSIONS, FRAMES, SENSOR, sequences, progress=False)
    build_keeping_scans(sequences / "00", settings.databases_dir / DEMO, get_encoder(DEFAULT_ENCODER), session="00")
    attach_to_database(POSE_MODEL, settings.databases_dir / DEMO)
