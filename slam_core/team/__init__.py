"""Team layer: what two robots compute and exchange at a rendezvous.

- :mod:`slam_core.team.transform` — the relative transform ``T_l0,j0`` between two robots'
  start frames from a mutual detection, with its first-order covariance.
- :mod:`slam_core.team.wire` — the versioned binary encoding of the team messages
  (``Hello``, ``MapDelta``, ``Ack``) and its single decode error ``WireFormatError``.
- :mod:`slam_core.team.polyline` — polynomial -> bounded-sag chain -> polynomials refitted
  in another frame.
- :mod:`slam_core.team.exchange` — what to send (new/changed since the last rendezvous)
  and how the receiver folds it into its map.
- :mod:`slam_core.team.baselines` — byte counts of the alternatives (raw points, grids).

Pure computation only: no sockets, no clocks, no files.
"""
