"""Prefect flows and tasks: thin wrappers over ``pipeline`` steps (no logic of their own)."""

import os

# Offline by design (README, "Running offline"): no telemetry, and a patient temporary server.
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
