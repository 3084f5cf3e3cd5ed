"""Online side of motiond: the streaming recogniser (``motiond serve``).

A message goes through :mod:`~motiond.daemon.server` (sockets, loop, reload,
drain), :mod:`~motiond.daemon.intake` (decode into batches, stream
declarations), :mod:`~motiond.daemon.pipeline` (window, project, invariants,
classify) and back to the server (publish). See :mod:`motiond.daemon.server`.
"""
