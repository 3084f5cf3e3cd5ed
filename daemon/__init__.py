"""Online side of motiond: the streaming recogniser (``motiond serve``)."""
