"""Team layer: what two robots compute and exchange at a rendezvous.

- :mod:`slam_core.team.transform` — the relative transform ``T_l0,j0`` between two robots'
  start frames from a mutual detection, with its first-order covariance.
- :mod:`slam_core.team.wire` — the versioned binary encoding of the team messages
  (``Hello``, ``MapDelta``, ``Ack``) and its single decode error ``WireFormatError``.

Pure computation only: no sockets, no clocks, no files.
"""
