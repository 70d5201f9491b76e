"""Rerun view of runs: live streaming while simulating, replay of logged runs, one ready layout.

- `ehvs_analysis.viewer.recording`: every call into the Rerun SDK (recording stream,
  sinks, series, the blueprint), entity paths and units in its docstring;
- `ehvs_analysis.viewer.processes`: the ``rerun`` viewer and server processes ehvs
  starts, the sockets it probes, and how they end with ehvs;
- `ehvs_analysis.viewer.replay`: run files replayed, overlaid.

Importing this package imports the Rerun SDK (through ``recording``); the CLI imports
it only for the verbs and flags that use Rerun.
"""

from .processes import (
    DEFAULT_GRPC_PORT,
    DEFAULT_HOST,
    DEFAULT_WEB_PORT,
    RerunProcess,
    ViewerError,
    serve_until_interrupted,
    spawn_viewer,
    start_server,
)
from .recording import (
    APPLICATION_ID,
    CONTROLLER_COLORS,
    ESTIMATE_COLORS,
    TIMELINE,
    LiveView,
    RecordingSinks,
    data_ranges,
    entity_prefix,
    layout,
    metrics_markdown,
    open_recording,
    run_events,
    run_prefix,
    send_layout,
    send_properties,
    send_run,
)
from .replay import Replay, ReplayRun, default_save_path, replay, replay_runs

__all__ = [
    "APPLICATION_ID",
    "CONTROLLER_COLORS",
    "DEFAULT_GRPC_PORT",
    "DEFAULT_HOST",
    "DEFAULT_WEB_PORT",
    "ESTIMATE_COLORS",
    "TIMELINE",
    "LiveView",
    "RecordingSinks",
    "Replay",
    "ReplayRun",
    "RerunProcess",
    "ViewerError",
    "data_ranges",
    "default_save_path",
    "entity_prefix",
    "layout",
    "metrics_markdown",
    "open_recording",
    "replay",
    "replay_runs",
    "run_events",
    "run_prefix",
    "send_layout",
    "send_properties",
    "send_run",
    "serve_until_interrupted",
    "spawn_viewer",
    "start_server",
]
