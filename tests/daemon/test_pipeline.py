"""The socket-free streaming pipeline: streaming equals batch, isolation of streams, bad input."""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from motiond.daemon.events import Prediction
from motiond.daemon.pipeline import Pipeline, PipelineSettings
from motiond.daemon.protocol import (
    CHANNELS_MISMATCH,
    OUT_OF_ORDER,
    RATE_UNSUPPORTED,
    TOO_MANY_STREAMS,
    WRONG_SHARD,
    WRONG_SIZE,
    FrameBlock,
    shard_of,
)
from motiond.errors import ConfigError
from motiond.io.loader import load_motion
from motiond.models.decoding import (
    ForwardRule,
    HysteresisRule,
    LabelRule,
    MajorityRule,
    OnsetRule,
    decode,
    window_log_scores,
)
from motiond.models.motion import Motion
from motiond.models.recogniser import Recogniser, load_recogniser
from motiond.models.recognition import window_descriptors, window_sums

pytestmark = pytest.mark.data

#: The window's own label: batch comparisons need it (the bundle smooths by default).
UNSMOOTHED = PipelineSettings(rule="majority", smoothing=1)


@pytest.fixture(scope="module")
def model(tiny_bundle: Path) -> Recogniser:
    return load_recogniser(tiny_bundle)


@pytest.fixture(scope="module")
def motions(tiny_held_out: list[tuple[Path, str]]) -> dict[str, Motion]:
    return {label: load_motion(path) for path, label in tiny_held_out}


def _model_frames(model: Recogniser, motion: Motion) -> np.ndarray:
    cols = [motion.channels.index(c) for c in model.channels]
    return motion.frames[:, cols].astype(np.float32)


def _feed(pipe: Pipeline, stream: str, frames: np.ndarray, chunk: int = 1, **declare: object):
    """Send frames in chunks; return the predictions (the stream is flushed at its end)."""
    out = []
    for seq, i in enumerate(range(0, len(frames), chunk)):
        extra = declare if seq == 0 else {}
        block = FrameBlock(
            stream,
            seq,
            i / 120.0,
            frames[i : i + chunk],
            extra.get("channels"),  # type: ignore[arg-type]
            extra.get("rate"),  # type: ignore[arg-type]
        )
        preds, errors, _ = pipe.process([block])
        assert errors == []
        out += preds
    tail, _ = pipe.flush(stream)
    return out + tail


def test_streaming_equals_batch_descriptors(model: Recogniser, motions: dict[str, Motion]) -> None:
    motion = motions["walk"]
    preds = _feed(Pipeline(model, UNSMOOTHED), "s", _model_frames(model, motion))
    # The batch path: the whole file's features, projected at once, windows from prefix sums.
    feats = model.preprocessor.features(motion)
    fit = model.project_with_fit(feats)[1] if model.uses_fit else None
    sums = window_sums(model.project(feats), model.spec.window, model.spec.hop, extras=fit)
    match = model.matcher.match(window_descriptors(model.spec, sums))
    assert len(preds) == len(match.labels) > 5
    assert [p.label for p in preds] == match.labels
    dist = [p.distance for p in preds]
    np.testing.assert_allclose(
        dist, match.distances[np.arange(len(dist)), match.nearest], rtol=1e-4
    )
    assert [p.seq for p in preds] == list(range(len(preds)))
    # Window j ends at preprocessed frame W-1 + j*hop, i.e. at (W-1 + j*hop)/40 s.
    np.testing.assert_allclose(
        [p.time_end for p in preds], (39 + 10 * np.arange(len(preds))) / 40.0, atol=1e-9
    )
    assert all(p.time_end - p.time_start == pytest.approx(39 / 40.0) for p in preds)


def test_chunking_and_interleaving_do_not_change_a_stream(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    alone = _feed(Pipeline(model), "w", walk)
    chunked = _feed(Pipeline(model), "w", walk, chunk=32)
    assert [p.label for p in chunked] == [p.label for p in alone]
    np.testing.assert_allclose(
        [p.distance for p in chunked], [p.distance for p in alone], rtol=1e-5
    )
    # Interleaved with two other streams, one frame of each per call.
    pipe = Pipeline(model)
    others = {k: _model_frames(model, m) for k, m in motions.items() if k != "walk"}
    got = []
    for t in range(len(walk)):
        blocks = [FrameBlock("w", t, t / 120, walk[t : t + 1], None, None)]
        blocks += [
            FrameBlock(k, t, t / 120, f[t : t + 1], None, None)
            for k, f in others.items()
            if t < len(f)
        ]
        preds, errors, _ = pipe.process(blocks)
        assert errors == []
        got += [p for p in preds if p.stream == "w"]
    got += pipe.flush("w")[0]
    assert [p.label for p in got] == [p.label for p in alone]
    np.testing.assert_allclose([p.distance for p in got], [p.distance for p in alone], rtol=1e-5)


def test_declared_channels_are_mapped(model: Recogniser, motions: dict[str, Motion]) -> None:
    motion = motions["golf"]
    ref = _feed(Pipeline(model), "g", _model_frames(model, motion))
    full = motion.frames.astype(np.float32)  # all 62 channels in file order
    got = _feed(Pipeline(model), "g", full, channels=tuple(motion.channels), rate=120.0)
    assert [p.label for p in got] == [p.label for p in ref]
    np.testing.assert_allclose([p.distance for p in got], [p.distance for p in ref], rtol=1e-5)


def test_streams_of_different_channel_layouts_in_one_call(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    ref = _feed(Pipeline(model), "ref", _model_frames(model, golf))
    full = golf.frames.astype(np.float32)
    order = np.random.default_rng(0).permutation(len(golf.channels))
    layouts = {
        "model": (_model_frames(model, golf), None),
        "file": (full, tuple(golf.channels)),
        "file-too": (full, tuple(golf.channels)),
        "shuffled": (full[:, order], tuple(golf.channels[i] for i in order)),
    }
    pipe = Pipeline(model)
    got: dict[str, list] = {k: [] for k in layouts}
    for t in range(0, len(full), 3):
        blocks = [
            FrameBlock(k, t // 3, t / 120, f[t : t + 3], ch if t == 0 else None, None)
            for k, (f, ch) in layouts.items()
        ]
        preds, errors, _ = pipe.process(blocks)
        assert errors == []
        for p in preds:
            got[p.stream].append(p)
    for k in layouts:
        got[k] += pipe.flush(k)[0]
        assert [p.label for p in got[k]] == [p.label for p in ref], k
        np.testing.assert_allclose(
            [p.distance for p in got[k]], [p.distance for p in ref], rtol=1e-5
        )


def test_bad_blocks_are_rejected_without_touching_any_stream(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    sit = _model_frames(model, motions["sit"])
    clean = _feed(Pipeline(model), "s", sit)
    pipe = Pipeline(model, PipelineSettings(max_streams=1))
    got, reasons = [], []
    for t in range(len(sit)):
        blocks = [FrameBlock("s", t, t / 120, sit[t : t + 1], None, None)]
        if t == 50:
            blocks.append(FrameBlock("s", t, t / 120, sit[:1] * 0, None, None))  # duplicate seq
            blocks.append(FrameBlock("s", 3, 0.0, sit[:1], None, None))  # old seq
            blocks.append(FrameBlock("other", 0, 0.0, sit[:1], None, None))  # beyond max_streams
        preds, errors, _stats = pipe.process(blocks)
        reasons += [e.reason for e in errors]
        got += preds
    got += pipe.flush("s")[0]
    assert reasons == [OUT_OF_ORDER, OUT_OF_ORDER, TOO_MANY_STREAMS]
    assert [p.label for p in got] == [p.label for p in clean]
    assert [p.distance for p in got] == [p.distance for p in clean]


def test_a_shard_takes_only_its_own_streams(model: Recogniser, motions: dict[str, Motion]) -> None:
    sit = _model_frames(model, motions["sit"])
    ids = [f"cam{i}" for i in range(12)]
    home = {s: shard_of(s, 3) for s in ids}
    assert set(home.values()) == {0, 1, 2}  # the ids cover every shard
    pipe = Pipeline(model, PipelineSettings(shard_index=1, shard_count=3))
    _, errors, stats = pipe.process([FrameBlock(s, 0, 0.0, sit[:1], None, None) for s in ids])
    assert sorted(pipe.stream_ids()) == sorted(s for s in ids if home[s] == 1)
    assert [e.stream for e in errors] == [s for s in ids if home[s] != 1]
    assert {e.reason for e in errors} == {WRONG_SHARD}
    assert stats.rejected[WRONG_SHARD] == len(errors)
    wrong = next(e for e in errors if home[e.stream] == 2)
    assert "belongs to shard 2 of 3" in wrong.detail
    # A stream of this shard is unaffected by the refused ones beside it.
    alone = _feed(Pipeline(model), "cam-own", sit)
    own = next(s for s in ids if home[s] == 1)
    mixed = Pipeline(model, PipelineSettings(shard_index=1, shard_count=3))
    others = [s for s in ids if home[s] != 1]
    got = []
    for t in range(len(sit)):
        blocks = [FrameBlock(own, t, t / 120, sit[t : t + 1], None, None)]
        blocks += [FrameBlock(o, t, t / 120, sit[t : t + 1], None, None) for o in others[:2]]
        preds, errors, _ = mixed.process(blocks)
        assert [e.reason for e in errors] == [WRONG_SHARD, WRONG_SHARD]
        got += preds
    got += mixed.flush(own)[0]
    assert [(p.label, p.distance) for p in got] == [(p.label, p.distance) for p in alone]


def test_shard_settings_are_checked() -> None:
    for index, count in ((1, 1), (-1, 2), (0, 0)):
        with pytest.raises(ConfigError, match="shard_index"):
            PipelineSettings(shard_index=index, shard_count=count)


def test_channel_and_rate_errors(model: Recogniser) -> None:
    pipe = Pipeline(model)
    names = ("a",) * 3
    _, errors, _ = pipe.process(
        [FrameBlock("x", 0, 0.0, np.zeros((1, 3), np.float32), names, None)]
    )
    assert [e.reason for e in errors] == [CHANNELS_MISMATCH]
    assert pipe.n_streams == 0
    d = len(model.channels)
    block = FrameBlock("y", 0, 0.0, np.zeros((1, d), np.float32), None, 1e-9)
    _, errors, _ = pipe.process([block])
    assert [e.reason for e in errors] == [RATE_UNSUPPORTED]
    assert pipe.n_streams == 0


def test_a_gap_restarts_the_window(model: Recogniser, motions: dict[str, Motion]) -> None:
    walk = _model_frames(model, motions["walk"])
    pipe = Pipeline(model)
    first, _, _ = pipe.process([FrameBlock("w", 0, 0.0, walk[:200], None, None)])
    assert first  # 200 raw frames (1.7 s) complete windows
    # seq 5 after seq 0: a gap; the stream starts over at the new timestamp.
    preds, errors, stats = pipe.process([FrameBlock("w", 5, 10.0, walk[:200], None, None)])
    assert errors == []
    assert stats.gaps == 1
    assert len(preds) == len(first)
    assert preds[0].time_start == pytest.approx(10.0)
    assert [p.label for p in preds] == [p.label for p in first]


def test_idle_streams_are_evicted(model: Recogniser) -> None:
    clock = [0.0]
    pipe = Pipeline(model, PipelineSettings(stream_ttl=5.0), clock=lambda: clock[0])
    d = len(model.channels)
    pipe.process([FrameBlock("a", 0, 0.0, np.zeros((1, d), np.float32), None, None)])
    clock[0] = 3.0
    pipe.process([FrameBlock("b", 0, 0.0, np.zeros((1, d), np.float32), None, None)])
    clock[0] = 6.0
    assert pipe.evict_idle() == ["a"]
    assert pipe.stream_ids() == ["b"]


def test_smoothing_and_publish_on_change(model: Recogniser, motions: dict[str, Motion]) -> None:
    frames = np.concatenate(
        [_model_frames(model, motions["walk"]), _model_frames(model, motions["sit"])]
    )
    every = _feed(Pipeline(model, UNSMOOTHED), "x", frames)
    changes = _feed(Pipeline(model, replace(UNSMOOTHED, publish_mode="change")), "x", frames)
    labels = [p.label for p in every]
    # A stream's label starts as unknown, so the opening unknown is no change.
    runs = [lab for i, lab in enumerate(labels) if lab != (labels[i - 1] if i else "unknown")]
    assert [p.label for p in changes] == runs
    assert [p.seq for p in changes] == list(range(len(changes)))
    smooth = _feed(Pipeline(model, PipelineSettings(rule="majority", smoothing=5)), "x", frames)
    flips = sum(a.label != b.label for a, b in itertools.pairwise(smooth))
    raw_flips = sum(a != b for a, b in itertools.pairwise(labels))
    assert flips <= raw_flips
    assert smooth[-1].label == "sit"


def test_a_stream_opens_unknown_until_a_clear_window_and_change_mode_skips_it(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    # A stream whose first window is less clear than a later one; an onset between them.
    for a, b in itertools.permutations(sorted(motions), 2):
        frames = np.concatenate(
            [_model_frames(model, motions[a]), _model_frames(model, motions[b])]
        )
        plain = _feed(Pipeline(model, PipelineSettings(onset_margin=0.0)), "x", frames)
        later = [p.margin for p in plain[1:] if p.margin > plain[0].margin and p.label != "unknown"]
        if later:
            break
    assert later, "no held-out stream of the tiny bundle opens less clearly than it goes on"
    onset = min(later)
    every = _feed(Pipeline(model, PipelineSettings(onset_margin=onset)), "x", frames)
    first = next(i for i, p in enumerate(every) if p.label != "unknown")
    assert first >= 1
    assert every[first].margin >= onset
    assert every[first].label == every[first].raw_label
    assert all(p.since == every[0].time_end for p in every[:first])
    assert every[first].since == every[first].time_end
    changes = _feed(
        Pipeline(model, PipelineSettings(onset_margin=onset, publish_mode="change")), "x", frames
    )
    assert changes[0].label == every[first].label != "unknown"
    assert (changes[0].seq, changes[0].frames) == (0, every[first].frames)
    # After a restart (a sequence gap) the next window is sent whatever it is (unknown
    # here, in the onset): the subscriber still holds the label from before.
    pipe = Pipeline(model, PipelineSettings(onset_margin=onset, publish_mode="change"))
    before, _, _ = pipe.process([FrameBlock("x", 0, 0.0, frames)])
    after, _, _ = pipe.process([FrameBlock("x", 2, 100.0, frames)])
    assert before[0].label == every[first].label
    assert after[0].label == "unknown"
    assert after[0].frames == every[0].frames
    assert after[1].label == every[first].label
    assert after[1].frames == every[first].frames


def test_since_is_the_onset_of_the_published_label(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    frames = np.concatenate(
        [_model_frames(model, motions["walk"]), _model_frames(model, motions["sit"])]
    )
    every = _feed(Pipeline(model, PipelineSettings(rule="majority", smoothing=3)), "x", frames)
    onset = None
    for i, p in enumerate(every):
        if i == 0 or p.label != every[i - 1].label:
            onset = p.time_end
        assert p.since == onset
    assert len({p.since for p in every}) >= 2  # the label did change
    changes = _feed(
        Pipeline(model, PipelineSettings(rule="majority", smoothing=3, publish_mode="change")),
        "x",
        frames,
    )
    assert [(p.label, p.since) for p in changes] == [
        (p.label, p.time_end) for i, p in enumerate(every) if p.since == p.time_end
    ]


@pytest.mark.parametrize(
    ("rule", "onset"),
    [
        (MajorityRule(3), 0.0),
        (MajorityRule(1), 0.0),
        (HysteresisRule(0.5, 2), 0.0),
        (ForwardRule(2.0), 0.0),
        (HysteresisRule(1.0, 2), 1.5),
        (MajorityRule(1), 3.0),
    ],
)
def test_the_published_label_is_the_rule_over_the_windows_scores(
    model: Recogniser, motions: dict[str, Motion], rule: LabelRule, onset: float
) -> None:
    frames = np.concatenate(
        [_model_frames(model, motions["walk"]), _model_frames(model, motions["sit"])]
    )
    name = rule.to_dict()["rule"]
    cfg = PipelineSettings(
        rule=name,
        smoothing=getattr(rule, "windows", None) if name == "majority" else None,
        hysteresis_windows=getattr(rule, "windows", None) if name == "hysteresis" else None,
        hysteresis_margin=getattr(rule, "margin", None),
        switch_cost=getattr(rule, "switch_cost", None),
        onset_margin=onset,
        top_k=len(model.classes),
    )
    pipe = Pipeline(model, cfg)
    if onset:
        rule = OnsetRule(rule, onset)  # type: ignore[arg-type]
    assert pipe.rule == rule
    preds = _feed(pipe, "x", frames)
    # The windows' evidence, rebuilt from what each prediction says.
    distances = np.array([[dict(p.top)[c] for c in model.classes] for p in preds])
    nearest = distances.argmin(axis=1)
    rejected = distances[np.arange(len(preds)), nearest] > model.matcher.thresholds_[nearest]
    states = (*model.classes, "unknown")
    want = [states[i] for i in decode(rule, window_log_scores(distances, rejected))]
    assert [p.label for p in preds] == want
    assert len(set(want)) >= 2
    if onset:
        # The stream opens unknown until a window's nearest class leads by the onset margin.
        first = next(i for i, p in enumerate(preds) if p.label != "unknown")
        assert preds[first].margin >= onset
        assert all(rejected[i] or preds[i].margin < onset for i in range(first))


def test_the_rule_defaults_to_the_bundles(model: Recogniser) -> None:
    # The tiny bundle was trained with the defaults: hysteresis, a lead of 1.0 in 2
    # windows, opened by a lead of 0.5.
    assert model.smoothing_windows == 5
    assert model.label_rule == OnsetRule(HysteresisRule(1.0, 2), 0.5)
    assert Pipeline(model).rule == OnsetRule(HysteresisRule(1.0, 2), 0.5)
    # The onset carries over to another rule, and a setting of 0 removes it.
    assert Pipeline(model, UNSMOOTHED).rule == OnsetRule(MajorityRule(1), 0.5)
    assert Pipeline(model, replace(UNSMOOTHED, onset_margin=0.0)).rule == MajorityRule(1)
    assert Pipeline(model, PipelineSettings(onset_margin=2.0)).rule == (
        OnsetRule(HysteresisRule(1.0, 2), 2.0)
    )
    plain = PipelineSettings(onset_margin=0.0)
    assert Pipeline(model, replace(plain, rule="majority")).rule == MajorityRule(5)
    assert Pipeline(model, replace(plain, rule="forward")).rule == ForwardRule()
    assert Pipeline(model, replace(plain, hysteresis_windows=3)).rule == HysteresisRule(1.0, 3)
    # Settings of another rule than the one chosen are not used.
    assert Pipeline(model, replace(plain, switch_cost=9.0, smoothing=2)).rule == (
        HysteresisRule(1.0, 2)
    )
    forward = replace(model, manifest={**model.manifest, "label_rule": ForwardRule(6.0).to_dict()})
    assert Pipeline(forward).rule == ForwardRule(6.0)
    assert Pipeline(forward, PipelineSettings(switch_cost=1.5)).rule == ForwardRule(1.5)
    assert Pipeline(forward, PipelineSettings(rule="majority")).rule == MajorityRule(5)
    # A bundle trained before the rule was a choice: the majority of its smoothing_windows.
    old = {k: v for k, v in model.manifest.items() if k != "label_rule"}
    assert Pipeline(replace(model, manifest={**old, "smoothing_windows": 3})).rule == (
        MajorityRule(3)
    )
    with pytest.raises(ConfigError, match="rule must be one of"):
        PipelineSettings(rule="vote")
    with pytest.raises(ConfigError, match="switch_cost"):
        PipelineSettings(switch_cost=-1.0)
    with pytest.raises(ConfigError, match="onset_margin"):
        PipelineSettings(onset_margin=float("nan"))


def test_a_stream_of_rejected_windows_publishes_unknown_under_every_rule(
    model: Recogniser,
) -> None:
    frames = np.zeros((200, len(model.channels)), dtype=np.float32)
    for rule in ("majority", "hysteresis", "forward"):
        preds = _feed(Pipeline(model, PipelineSettings(rule=rule)), "x", frames)
        assert preds
        assert {p.label for p in preds} == {"unknown"}, rule


def test_window_must_match_the_bundle(model: Recogniser) -> None:
    with pytest.raises(ConfigError, match="retrain"):
        Pipeline(model, PipelineSettings(window=20))
    with pytest.raises(ConfigError, match="publish_mode"):
        PipelineSettings(publish_mode="sometimes")


def test_hop_may_not_exceed_the_bundles_window(model: Recogniser) -> None:
    # Only the hop set: the configuration cannot compare it with a window it does not know.
    window = model.spec.window
    assert Pipeline(model, PipelineSettings(hop=window)).hop == window
    with pytest.raises(ConfigError, match="never be classified"):
        Pipeline(model, PipelineSettings(hop=window + 1))


def test_a_gap_inside_one_call_equals_separate_calls(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    blocks = [FrameBlock("w", i, i / 120, walk[i : i + 1], None, None) for i in range(150)]
    blocks += [
        FrameBlock("w", 160 + i, 2.0 + i / 120, walk[i : i + 1], None, None) for i in range(150)
    ]
    one, errors, stats = Pipeline(model).process(blocks)
    assert errors == []
    assert stats.gaps == 1
    split = Pipeline(model)
    two = split.process(blocks[:150])[0] + split.process(blocks[150:])[0]
    assert [(p.frames, p.time_end, p.label) for p in one] == [
        (p.frames, p.time_end, p.label) for p in two
    ]
    assert one[-1].time_start >= 2.0


def test_frames_of_the_wrong_width_are_rejected(model: Recogniser) -> None:
    from motiond.daemon.protocol import WRONG_SIZE

    pipe = Pipeline(model)
    d = len(model.channels)
    _, errors, _ = pipe.process(
        [FrameBlock("a", 0, 0.0, np.zeros((1, d - 1), np.float32), None, None)]
    )
    assert [e.reason for e in errors] == [WRONG_SIZE]
    assert pipe.n_streams == 0


def test_input_far_from_every_class_is_unknown(model: Recogniser) -> None:
    rng = np.random.default_rng(0)
    d = len(model.channels)
    for name, frames in {
        "zeros": np.zeros((400, d), np.float32),
        "noise": rng.normal(scale=30.0, size=(400, d)).astype(np.float32),
    }.items():
        pipe = Pipeline(model)
        preds, errors, _ = pipe.process([FrameBlock(name, 0, 0.0, frames, None, None)])
        preds += pipe.flush(name)[0]
        assert errors == []
        assert len(preds) > 5
        assert {p.label for p in preds} == {"unknown"}, name
        assert all(p.raw_label in model.classes for p in preds)
        off = Pipeline(model, PipelineSettings(rejection=False))
        kept = off.process([FrameBlock(name, 0, 0.0, frames, None, None)])[0]
        assert "unknown" not in {p.label for p in kept}


def _blocks(
    stream: str,
    frames: np.ndarray,
    k: int,
    seq0: int = 0,
    t0: float = 0.0,
    rate: float | None = None,
) -> list[FrameBlock]:
    """K-frame blocks of ``frames`` from ``seq0``; the first declares ``rate``."""
    return [
        FrameBlock(
            stream, seq0 + j, t0 + i / 120, frames[i : i + k], None, rate if j == 0 else None
        )
        for j, i in enumerate(range(0, len(frames), k))
    ]


def _run(pipe: Pipeline, blocks: list[FrameBlock]) -> list[Prediction]:
    """One process call per block, none rejected; the predictions."""
    out: list[Prediction] = []
    for block in blocks:
        preds, errors, _ = pipe.process([block])
        assert errors == []
        out += preds
    return out


def test_a_stream_that_keeps_sending_is_not_evicted(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    # Its next message, nothing declared: the common path must keep it alive too.
    walk = _model_frames(model, motions["walk"])
    clock = [0.0]
    pipe = Pipeline(model, PipelineSettings(stream_ttl=5.0), clock=lambda: clock[0])
    for seq, t in enumerate((0.0, 4.0, 8.0, 12.0)):
        clock[0] = t
        pipe.process([FrameBlock("a", seq, t, walk[seq : seq + 1], None, None)])
    clock[0] = 16.9
    assert pipe.evict_idle() == []
    clock[0] = 17.1
    assert pipe.evict_idle() == ["a"]


def test_a_reused_slot_starts_clean(model: Recogniser, motions: dict[str, Motion]) -> None:
    pipe = Pipeline(model, UNSMOOTHED)
    _run(pipe, _blocks("old", _model_frames(model, motions["walk"])[:90], 30))
    pipe.close("old")
    sit = _model_frames(model, motions["sit"])
    got = _run(pipe, _blocks("new", sit, 10))  # in the slot "old" left
    want = _run(Pipeline(model, UNSMOOTHED), _blocks("new", sit, 10))
    assert len(want) > 3
    assert [(p.frames, p.label, p.distance) for p in got] == [
        (p.frames, p.label, p.distance) for p in want
    ]


def test_a_new_rate_restarts_the_stream_at_that_rate(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    golf = _model_frames(model, motions["golf"])
    at_60 = golf[::2]  # the same motion, taken as 60 Hz
    pipe = Pipeline(model, UNSMOOTHED)
    _run(pipe, _blocks("s", golf[:200], 20, rate=120.0))
    got = _run(pipe, _blocks("s", at_60, 10, seq0=10, t0=5.0, rate=60.0))
    want = _run(Pipeline(model, UNSMOOTHED), _blocks("s", at_60, 10, t0=5.0, rate=60.0))
    assert len(want) > 3
    assert [(p.frames, p.label, p.time_start) for p in got] == [
        (p.frames, p.label, p.time_start) for p in want
    ]
    np.testing.assert_allclose([p.distance for p in got], [p.distance for p in want], rtol=1e-6)


def test_top_k_lists_the_nearest_classes(model: Recogniser, motions: dict[str, Motion]) -> None:
    walk = _model_frames(model, motions["walk"])
    for k in (1, 2):
        preds = _run(Pipeline(model, PipelineSettings(top_k=k)), _blocks("w", walk, 40))
        assert preds
        for p in preds:
            assert len(p.top) == k
            assert p.top[0] == (p.raw_label, pytest.approx(p.distance))
            distances = [d for _, d in p.top]
            assert distances == sorted(distances)
            assert len({c for c, _ in p.top}) == k


def test_inference_in_chunks_of_batch_max_frames_changes_nothing(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    block = [FrameBlock("w", 0, 0.0, _model_frames(model, motions["walk"])[:600], None, None)]
    want, _, _ = Pipeline(model, UNSMOOTHED).process(block)
    got, _, stats = Pipeline(model, replace(UNSMOOTHED, batch_max_frames=7)).process(block)
    assert max(stats.inference_frames) <= 7 < sum(stats.inference_frames)
    assert len(want) > 3
    assert [(p.frames, p.label) for p in got] == [(p.frames, p.label) for p in want]
    np.testing.assert_allclose([p.distance for p in got], [p.distance for p in want], rtol=1e-6)


def test_a_gap_also_forgets_the_smoothing_history(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    sit = _model_frames(model, motions["sit"])
    smoothed = PipelineSettings(rule="majority", smoothing=5)
    pipe = Pipeline(model, smoothed)
    before = _run(pipe, _blocks("x", walk, 30))
    after = _run(pipe, _blocks("x", sit, 30, seq0=1000, t0=100.0))  # a gap in seq
    fresh = _run(Pipeline(model, smoothed), _blocks("x", sit, 30, t0=100.0))
    assert [p.label for p in after] == [p.label for p in fresh]
    # The history the gap dropped would have outvoted the first sit windows.
    assert before[-1].label != fresh[0].label


# ------------------------------------------------------------- a producer's new run


def _epoch_blocks(stream: str, frames: np.ndarray, k: int, epoch: str | int | None, **kw: object):
    """:func:`_blocks`, every block carrying ``epoch``."""
    return [replace(b, epoch=epoch) for b in _blocks(stream, frames, k, **kw)]  # type: ignore[arg-type]


def _at_seq_400(model: Recogniser, walk: np.ndarray, epoch: str | None = None) -> Pipeline:
    """A pipeline holding stream s at seq 400: walk's first 401 frames, one per message."""
    pipe = Pipeline(model, UNSMOOTHED)
    blocks = _epoch_blocks("s", walk[:401], 1, epoch, rate=120.0)
    assert blocks[-1].seq == 400
    assert _run(pipe, blocks)
    assert pipe._streams["s"].next_seq == 401
    return pipe


def _same(got: list[Prediction], want: list[Prediction]) -> None:
    assert len(want) > 3
    assert [(p.frames, p.label, p.time_start) for p in got] == [
        (p.frames, p.label, p.time_start) for p in want
    ]
    np.testing.assert_allclose([p.distance for p in got], [p.distance for p in want], rtol=1e-6)


def test_a_declaring_seq_0_starts_a_stream_at_seq_400_over(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    """A producer that restarts (or a second `motiond replay`) sends seq 0 with its
    declaration again: the stream starts over as a new one would, not out_of_order."""
    walk = _model_frames(model, motions["walk"])
    sit = _model_frames(model, motions["sit"])
    pipe = _at_seq_400(model, walk)
    again = _blocks("s", sit, 10, t0=50.0, rate=120.0)  # seq 0 declares the rate
    preds, errors, stats = pipe.process(again[:1])
    assert errors == []
    assert stats.restarts == Counter({"declared_seq0": 1})
    assert stats.gaps == 0
    got = preds + _run(pipe, again[1:])
    assert pipe._streams["s"].next_seq == len(again)
    fresh = _run(Pipeline(model, UNSMOOTHED), again)
    _same(got, fresh)  # windows and resampler started over, at the new run's t
    # Its predictions go on numbering: subscribers see no gap.
    assert got[0].seq > 0
    assert [p.seq for p in got] == list(range(got[0].seq, got[0].seq + len(got)))


def test_a_new_epoch_starts_the_stream_over(model: Recogniser, motions: dict[str, Motion]) -> None:
    walk = _model_frames(model, motions["walk"])
    sit = _model_frames(model, motions["sit"])
    pipe = _at_seq_400(model, walk, epoch="run-1")
    # The new run declares nothing and need not begin at seq 0: its numbering is its own.
    new = _epoch_blocks("s", sit, 10, 2, seq0=7, t0=50.0)
    preds, errors, stats = pipe.process(new[:1])
    assert errors == []
    assert stats.restarts == Counter({"epoch": 1})
    assert stats.gaps == 0
    assert pipe._streams["s"].epoch == 2
    got = preds + _run(pipe, new[1:])
    _same(got, _run(Pipeline(model, UNSMOOTHED), new))
    # An integer epoch is not the string of its digits.
    _, errors, stats = pipe.process(_epoch_blocks("s", sit[:10], 10, "2"))
    assert (errors, stats.restarts) == ([], Counter({"epoch": 1}))


def test_a_repeated_seq_of_the_same_epoch_is_still_refused(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    pipe = _at_seq_400(model, walk, epoch="run-1")
    clean = _at_seq_400(model, walk, epoch="run-1")
    first = replace(_blocks("s", walk[:1], 1, rate=120.0)[0], epoch="run-1")
    dupes = [
        first,  # the run's first message again, declaration and all
        replace(first, time=9.0),  # another seq 0 of this run
        FrameBlock("s", 400, 400 / 120, walk[400:401], epoch="run-1"),
        FrameBlock("s", 399, 399 / 120, walk[399:400], None, 120.0, "run-1"),
    ]
    for block in dupes:
        preds, errors, stats = pipe.process([block])
        assert [e.reason for e in errors] == [OUT_OF_ORDER], block
        assert (preds, stats.restarts, stats.messages) == ([], Counter(), 0)
    held = pipe._streams["s"]
    assert (held.next_seq, held.epoch) == (401, "run-1")
    # The stream goes on as if the duplicates never came.
    rest = _epoch_blocks("s", walk[401:], 1, "run-1", seq0=401, t0=401 / 120)
    got, want = _run(pipe, rest), _run(clean, rest)
    assert len(want) > 3
    assert [(p.seq, p.frames, p.label, p.distance) for p in got] == [
        (p.seq, p.frames, p.label, p.distance) for p in want
    ]


def test_a_message_without_epoch_continues_the_streams_epoch(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    pipe = Pipeline(model, UNSMOOTHED)
    clean = Pipeline(model, UNSMOOTHED)
    blocks = _blocks("s", walk, 10, rate=120.0)
    # Only the first message names the run (the epoch's key is optional after it).
    blocks[0] = replace(blocks[0], epoch="run-1")
    got, want = _run(pipe, blocks[:5]), _run(clean, blocks[:5])
    # Then the same epoch again: the same run, no restart, no gap.
    blocks[5] = replace(blocks[5], epoch="run-1")
    for block in blocks[5:]:
        preds, errors, stats = pipe.process([block])
        assert (errors, stats.restarts, stats.gaps) == ([], Counter(), 0)
        got += preds
    want += _run(clean, blocks[5:])
    assert pipe._streams["s"].epoch == "run-1"
    assert [(p.seq, p.frames, p.label) for p in got] == [(p.seq, p.frames, p.label) for p in want]
    # Without an epoch, an older seq is still a duplicate.
    _, errors, _ = pipe.process([replace(blocks[3], epoch=None)])
    assert [e.reason for e in errors] == [OUT_OF_ORDER]


def test_a_copy_of_the_runs_first_message_is_a_duplicate(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    """Without an epoch, a declaring seq 0 is a new run unless it is the very message that
    began the current one (same t, declaration and frames): a retransmission."""
    walk = _model_frames(model, motions["walk"])
    pipe = Pipeline(model, UNSMOOTHED)
    blocks = _blocks("s", walk[:100], 10, rate=120.0)
    _run(pipe, blocks)
    copy = replace(blocks[0], frames=blocks[0].frames.copy())
    _, errors, stats = pipe.process([copy])
    assert ([e.reason for e in errors], stats.restarts) == ([OUT_OF_ORDER], Counter())
    # Anything else in it makes it another message: a new run.
    for other in (
        replace(copy, time=0.5),
        replace(copy, frames=copy.frames + 1),
        replace(copy, frames=walk[:20]),
        replace(copy, rate=None, channels=tuple(model.channels)),
    ):
        _, errors, stats = pipe.process([other])
        assert (errors, stats.restarts) == ([], Counter({"declared_seq0": 1})), other
        # That new run's own first message is the one a copy is compared with now.
        _, errors, _ = pipe.process([replace(other)])
        assert [e.reason for e in errors] == [OUT_OF_ORDER]
    # A seq 0 that declares nothing begins no run: it is just an old seq.
    _, errors, _ = pipe.process([replace(copy, time=7.0, rate=None)])
    assert [e.reason for e in errors] == [OUT_OF_ORDER]


def test_a_new_run_inside_one_call_equals_separate_calls(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    sit = _model_frames(model, motions["sit"])
    blocks = _blocks("s", walk[:300], 30, rate=120.0) + _blocks("s", sit, 30, t0=9.0, rate=120.0)
    blocks += _epoch_blocks("s", walk[:300], 30, "e", seq0=3, t0=20.0)
    separate = Pipeline(model, UNSMOOTHED)
    want = _run(separate, blocks)
    preds, errors, stats = Pipeline(model, UNSMOOTHED).process(blocks)
    assert errors == []
    assert stats.restarts == Counter({"declared_seq0": 1, "epoch": 1})
    assert [(p.seq, p.frames, p.label, p.time_start) for p in preds] == [
        (p.seq, p.frames, p.label, p.time_start) for p in want
    ]


def test_a_refused_new_run_leaves_the_stream_as_it_was(
    model: Recogniser, motions: dict[str, Motion]
) -> None:
    walk = _model_frames(model, motions["walk"])
    pipe = _at_seq_400(model, walk, epoch="run-1")
    d = len(model.channels)
    for block, reason in (
        (FrameBlock("s", 0, 0.0, walk[:1], None, 1e-9, "run-2"), RATE_UNSUPPORTED),
        (FrameBlock("s", 0, 0.0, np.zeros((1, 3), np.float32), ("a", "b", "c")), CHANNELS_MISMATCH),
        (FrameBlock("s", 0, 0.0, np.zeros((1, d + 1), np.float32), None, 120.0), WRONG_SIZE),
    ):
        _, errors, stats = pipe.process([block])
        assert [e.reason for e in errors] == [reason]
        assert stats.restarts == Counter()
    held = pipe._streams["s"]
    assert (held.next_seq, held.epoch, held.rate) == (401, "run-1", 120.0)
