"""Reading motion capture: ASF/AMC, BVH, plain arrays, and labels tables.

Used by the trainer, ``replay``, ``evaluate`` and ``describe`` alike;
:func:`motiond.io.loader.load_motion` is the one entry point for motion files,
:func:`motiond.io.labels.read_index` the one for labels tables.
"""
