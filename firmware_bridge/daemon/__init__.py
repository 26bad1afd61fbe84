"""The onboard daemon of one robot (``polyslam run``): one module per responsibility.

    config.py     the robot's TOML file -> DaemonConfig (validated, one-line errors)
    link.py       the serial link: bring-up, sensing, wheel commands, counters (all I/O)
    odometry.py   encoder counts -> wheel increments (32-bit wrap, counter resets)
    motion.py     motion plans: control schedule, reactive wall-follow, idle
    safety.py     IR proximity override (stop and turn)
    state.py      snapshots on disk: atomic write, refusal of foreign or corrupt files
    steplog.py    the append-only step log and its deterministic replay
    status.py     status.json for ``polyslam status``
    notify.py     the systemd sd_notify protocol (READY, WATCHDOG, STATUS, STOPPING)
    clock.py      the loop's clock: monotonic time and a sleep that signals interrupt
    loop.py       the control loop tying them together

Estimation is :class:`slam_core.slam.PolySlam`; it never sees the link.  Formats and the
safety behaviour are described in docs/daemon.md.
"""
