"""The semslam application: CLI, orchestrator and the node shell of each process (imported as ``semslam_app``)."""
