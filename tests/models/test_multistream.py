"""Many streams at once: MultiStreamPreprocessor equals one PreprocessStream per slot."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from synthetic import walking_in_circles

from motiond.errors import SpecError
from motiond.models.multistream import MultiStreamPreprocessor, SlotError
from motiond.models.preprocess import Preprocessor, PreprocessStream

RATES = [120.0, 100.0, 60.0, 40.0, 30.0]
#: (root, unwrap, normalize, scale)
MODES = [
    ("velocity", True, False, None),
    ("velocity", True, True, "std"),
    ("drop", True, True, None),
    ("raw", True, False, None),
    ("velocity", False, True, "std"),
    ("raw", False, True, None),
]


def _spinning(n_frames: int, rate: float, seed: int) -> np.ndarray:
    """Raw frames of a synthetic walk whose ``lfemur.ry`` keeps turning through +-180 deg."""
    motion = walking_in_circles(n_frames=max(n_frames, 2), frame_rate=rate, seed=seed)
    frames = motion.frames.copy()
    t = np.arange(motion.n_frames) / rate
    col = motion.index(["lfemur.ry"])[0]
    frames[:, col] = (170.0 + 300.0 * t + 180.0) % 360.0 - 180.0
    return frames[:n_frames]


@cache
def _spec(root: str, unwrap: bool, scale: str | None) -> Preprocessor:
    motion = walking_in_circles()
    motion = motion.replace(frames=_spinning(motion.n_frames, 120.0, 0))
    return Preprocessor(root=root, unwrap=unwrap, scale=scale).fit(motion)  # type: ignore[arg-type]


def _inputs(spec: Preprocessor, frames: np.ndarray) -> np.ndarray:
    motion = walking_in_circles(n_frames=2)
    return frames[:, motion.index(spec.input_channels_)]


def _check(got: np.ndarray, want: np.ndarray, exact: bool) -> None:
    assert got.shape == want.shape
    if exact:
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def _run_interleaved(
    spec: Preprocessor,
    streams: list[np.ndarray],
    rates: list[float],
    seed: int,
    *,
    normalize: bool,
    exact: bool,
    max_chunk: int,
    max_entries: int,
    gaps: float,
) -> None:
    """Feed ``streams`` in random interleaved batches to both; compare every call's outputs."""
    rng = np.random.default_rng(seed)
    ms = MultiStreamPreprocessor(spec, capacity=2, normalize=normalize, exact=exact)
    slots = [3 * i + 1 for i in range(len(streams))]  # sparse slots: capacity must grow
    refs: dict[int, PreprocessStream] = {}
    pos = [0] * len(streams)
    while True:
        live = [i for i in range(len(streams)) if pos[i] < streams[i].shape[0]]
        if not live:
            break
        if refs and rng.random() < gaps:
            # A gap (reset) or an end of stream (flush) in one slot.
            i = int(rng.choice([i for i in live if slots[i] in refs] or live))
            slot = slots[i]
            if slot in refs:
                if rng.random() < 0.5:
                    ms.reset(slot)
                    refs[slot].reset()
                else:
                    _check(ms.flush(slot), refs[slot].flush(), exact)
        batch_slots, batch_frames = [], []
        chunks: dict[int, list[np.ndarray]] = {}
        for _ in range(int(rng.integers(1, max_entries + 1))):
            live = [i for i in range(len(streams)) if pos[i] < streams[i].shape[0]]
            if not live:
                break
            i = int(rng.choice(live))
            slot = slots[i]
            if slot not in refs:  # open on first use: rates (and ring sizes) arrive late
                ms.open(slot, rates[i])
                refs[slot] = PreprocessStream(spec, rates[i], normalize=normalize)
            k = int(rng.integers(1, max_chunk + 1))
            chunk = streams[i][pos[i] : pos[i] + k]
            pos[i] += chunk.shape[0]
            batch_slots += [slot] * chunk.shape[0]
            batch_frames.append(chunk)
            chunks.setdefault(slot, []).append(chunk)
        out_slots, out_frames = ms.update(np.array(batch_slots), np.concatenate(batch_frames))
        assert out_frames.shape == (out_slots.shape[0], len(spec.feature_names_))
        assert set(out_slots.tolist()) <= set(chunks)
        for slot, parts in chunks.items():
            # The slot's frames of one batch are one chunk for its PreprocessStream.
            _check(out_frames[out_slots == slot], refs[slot].update(np.concatenate(parts)), exact)
    for i, slot in enumerate(slots):
        if slot in refs:
            _check(ms.flush(slot), refs[slot].flush(), exact)
            assert ms.latency_frames(slot) == refs[slot].latency_frames
            ms.close(slot)
            assert not ms.is_open(slot)
        else:
            assert streams[i].shape[0] == 0


streams_strategy = st.lists(
    st.tuples(st.sampled_from(RATES), st.integers(1, 160)), min_size=1, max_size=4
)


@settings(max_examples=80, deadline=None)
@given(
    st.sampled_from(MODES),
    streams_strategy,
    st.integers(0, 2**32 - 1),
    st.integers(1, 40),
    st.integers(1, 12),
    st.sampled_from([0.0, 0.05, 0.2]),
    st.booleans(),
)
def test_interleaved_streams_equal_one_stream_per_slot(
    mode: tuple[str, bool, bool, str | None],
    layout: list[tuple[float, int]],
    seed: int,
    max_chunk: int,
    max_entries: int,
    gaps: float,
    exact: bool,
) -> None:
    root, unwrap, normalize, scale = mode
    spec = _spec(root, unwrap, scale)
    streams = [_inputs(spec, _spinning(n, rate, seed=k)) for k, (rate, n) in enumerate(layout)]
    _run_interleaved(
        spec,
        streams,
        [rate for rate, _ in layout],
        seed,
        normalize=normalize,
        exact=exact,
        max_chunk=max_chunk,
        max_entries=max_entries,
        gaps=gaps,
    )


@pytest.mark.parametrize("exact", [False, True])
def test_one_frame_per_message_from_many_streams(exact: bool) -> None:
    # The daemon's case: every stream sends one frame per message, phases all different.
    spec = _spec("velocity", True, "std")
    rng = np.random.default_rng(7)
    streams = [
        _inputs(spec, _spinning(int(rng.integers(20, 200)), RATES[k % 5], seed=k))
        for k in range(12)
    ]
    _run_interleaved(
        spec,
        streams,
        [RATES[k % 5] for k in range(12)],
        1,
        normalize=True,
        exact=exact,
        max_chunk=1,
        max_entries=12,
        gaps=0.02,
    )


def test_a_slot_with_more_frames_than_its_ring_takes_sub_rounds() -> None:
    spec = _spec("velocity", True, None)
    data = {
        0: _inputs(spec, _spinning(300, 120.0, seed=3)),
        5: _inputs(spec, _spinning(250, 30.0, seed=4)),
    }
    rates = {0: 120.0, 5: 30.0}
    ms = MultiStreamPreprocessor(spec, exact=True)
    for slot, rate in rates.items():
        ms.open(slot, rate)
    # One batch, the two slots randomly interleaved, each slot's frames in order.
    slots = np.r_[np.zeros(300, dtype=int), np.full(250, 5)]
    np.random.default_rng(0).shuffle(slots)
    frames = np.empty((slots.size, len(spec.input_channels_)))
    for slot, x in data.items():
        frames[slots == slot] = x
    out_slots, out = ms.update(slots, frames)
    for slot, x in data.items():
        ref = PreprocessStream(spec, rates[slot], normalize=False)
        np.testing.assert_array_equal(out[out_slots == slot], ref.update(x))
        np.testing.assert_array_equal(ms.flush(slot), ref.flush())


def test_a_faster_rate_opened_mid_stream_has_a_ring_of_its_own() -> None:
    spec = _spec("velocity", True, None)
    x = _inputs(spec, _spinning(200, 30.0, seed=5))
    y = _inputs(spec, _spinning(100, 120.0, seed=6))
    ms = MultiStreamPreprocessor(spec, exact=True)
    ref = PreprocessStream(spec, 30.0, normalize=False)
    ms.open(2, 30.0)
    slow = ms._rings[ms._group[2]]
    assert slow is not None
    _, a = ms.update(np.full(77, 2), x[:77])
    ms.open(0, 120.0)  # needs more history: its own, longer ring; slot 2's stays as it was
    fast = ms._rings[ms._group[0]]
    assert fast is not None
    assert fast.size > slow.size
    assert ms._rings[ms._group[2]] is slow
    slots, b = ms.update(np.r_[np.full(123, 2), np.zeros(100, dtype=int)], np.r_[x[77:], y])
    got = np.concatenate([a, b[slots == 2], ms.flush(2)])
    np.testing.assert_array_equal(got, np.concatenate([ref.update(x), ref.flush()]))


def test_a_rate_group_ends_with_its_last_slot() -> None:
    spec = _spec("velocity", True, None)
    ms = MultiStreamPreprocessor(spec, capacity=64)
    for slot in range(40):
        ms.open(slot, 120.0)
    base = ms._rings[ms._group[0]]
    assert base is not None
    rows = base.data.shape[0]
    # Streams at many odd rates come and go: nothing of them stays.
    for k, rate in enumerate(np.linspace(97.0, 990.0, 25)):
        ms.open(40 + k % 3, float(rate))
        ms.update(np.full(50, 40 + k % 3), np.zeros((50, len(spec.input_channels_))))
        ms.close(40 + k % 3)
    assert ms.n_rate_groups == 1
    assert [r for r in ms._rings if r is not None] == [base]
    assert base.data.shape[0] == rows  # the 120 Hz rows were never re-laid out
    # The freed group index and its slots serve a new rate as a fresh group.
    x = _inputs(spec, _spinning(90, 60.0, seed=2))
    ms.open(41, 60.0)
    ref = PreprocessStream(spec, 60.0, normalize=False)
    _, out = ms.update(np.full(90, 41), x)
    _check(out, ref.update(x), exact=False)
    assert ms.n_rate_groups == 2


def test_whole_motion_equals_transform() -> None:
    spec = _spec("velocity", True, "std")
    x = _inputs(spec, _spinning(358, 120.0, seed=9))
    ms = MultiStreamPreprocessor(spec, normalize=True)
    ms.open(17, 120.0)
    _, out = ms.update(np.full(x.shape[0], 17), x)
    got = np.concatenate([out, ms.flush(17)])
    motion = walking_in_circles(n_frames=358, frame_rate=120.0, seed=9)
    motion = motion.replace(frames=_spinning(358, 120.0, seed=9))
    np.testing.assert_allclose(got, spec.transform(motion), rtol=1e-9, atol=1e-9)
    assert got.shape == (120, len(spec.feature_names_))


# ---------------------------------------------------------------- slots and errors


def test_slots_open_reset_close_and_grow() -> None:
    spec = _spec("velocity", True, None)
    ms = MultiStreamPreprocessor(spec, capacity=4)
    ms.open(3, 120.0)
    ms.open(9, 30.0)
    assert ms.capacity == 16
    assert ms.latency_frames(3) == spec.stream(120.0).latency_frames == 19
    with pytest.raises(SlotError, match="already open"):
        ms.open(3, 120.0)
    with pytest.raises(SlotError, match="not open"):
        ms.update(np.array([3, 4]), np.zeros((2, len(spec.input_channels_))))
    with pytest.raises(SlotError, match="not open"):
        ms.update(np.array([99]), np.zeros((1, len(spec.input_channels_))))
    with pytest.raises(SpecError, match="expected"):
        ms.update(np.array([3]), np.zeros((1, 3)))
    with pytest.raises(SpecError, match="positive"):
        ms.open(5, -1.0)
    assert ms.flush(3).shape == (0, ms.n_features)
    slots, out = ms.update(np.array([], dtype=int), np.zeros((0, len(spec.input_channels_))))
    assert slots.shape == (0,)
    assert out.shape == (0, ms.n_features)

    # A closed slot can carry a new stream at another rate; nothing of the old one remains.
    x = _inputs(spec, _spinning(90, 120.0, seed=1))
    ms.update(np.full(50, 3), x[:50])
    ms.close(3)
    ms.open(3, 60.0)
    ref = PreprocessStream(spec, 60.0, normalize=False)
    _, out = ms.update(np.full(40, 3), x[50:])
    np.testing.assert_allclose(out, ref.update(x[50:]), rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- real CMU trials

CMU_TRIALS = ["35/35_01", "16/16_15", "64/64_01"]


@pytest.fixture(scope="module")
def cmu_motions(cmu_dir):
    from motiond.io.loader import load_motion

    return [load_motion(cmu_dir / f"{name}.amc") for name in CMU_TRIALS]


@pytest.mark.data
@pytest.mark.parametrize(("root", "normalize"), [("velocity", True), ("drop", False)])
def test_cmu_streams_equal_transform(cmu_motions, root: str, normalize: bool) -> None:
    spec = Preprocessor(target_rate=40, root=root, scale="std").fit(cmu_motions)  # type: ignore[arg-type]
    assert len(spec.input_channels_) == 50
    raw = [spec.inputs(m) for m in cmu_motions]
    # Six streams, one frame per message, starting at different ticks; three of them
    # declared at other rates (the same frames, taken as 100, 60 and 40 Hz).
    rates = [120.0, 120.0, 120.0, 100.0, 60.0, 40.0]
    data = [raw[0], raw[1][:400], raw[2][5:400], raw[0][100:], raw[1][:600:2], raw[2][:900:3]]
    start = [0, 3, 7, 1, 2, 0]
    ms = MultiStreamPreprocessor(spec, capacity=8, normalize=normalize)
    for slot, rate in enumerate(rates):
        ms.open(slot, rate)
    got: list[list[np.ndarray]] = [[] for _ in rates]
    for tick in range(max(s + d.shape[0] for s, d in zip(start, data, strict=True))):
        ks = [k for k in range(len(rates)) if 0 <= tick - start[k] < data[k].shape[0]]
        slots, out = ms.update(np.array(ks), np.stack([data[k][tick - start[k]] for k in ks]))
        for k in ks:
            got[k].append(out[slots == k])
    for k, rate in enumerate(rates):
        got[k].append(ms.flush(k))
        ref = PreprocessStream(spec, rate, normalize=normalize)
        want = np.concatenate([ref.update(data[k]), ref.flush()])
        np.testing.assert_allclose(np.concatenate(got[k]), want, rtol=1e-9, atol=1e-9)
    # Stream 0 is the whole first trial: the batch transform.
    whole = spec.transform(cmu_motions[0]) if normalize else spec.features(cmu_motions[0])
    np.testing.assert_allclose(np.concatenate(got[0]), whole, rtol=1e-9, atol=1e-9)


def test_a_failed_open_leaves_no_rate_group(monkeypatch: pytest.MonkeyPatch) -> None:
    from motiond.models import resample

    ms = MultiStreamPreprocessor(_spec("velocity", True, None))
    ms.open(0, 120.0)

    def no_memory(self: object) -> int:
        raise MemoryError

    monkeypatch.setattr(resample.HistoryRing, "take", no_memory)
    with pytest.raises(MemoryError):
        ms.open(1, 60.0)
    assert ms.n_rate_groups == 1
    assert not ms.is_open(1)
    monkeypatch.undo()
    ms.open(1, 60.0)  # and the rate can be opened once memory is there
    assert ms.n_rate_groups == 2
