"""Data location and labels tables."""

from __future__ import annotations

import pytest

from motiond.data import DATA_ENV, data_root
from motiond.errors import ConfigError
from motiond.io.labels import read_index


def test_data_root_follows_the_environment(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(DATA_ENV, str(tmp_path))
    assert data_root() == tmp_path.resolve()


def test_labels_table_keeps_extra_columns(tmp_path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text("file\tlabel\tsubject\tframes\tnote\na/a_01.amc\twalk\ta\t120\tfirst\n")
    (row,) = read_index(table)
    assert (row.file, row.label, row.subject, row.frames) == ("a/a_01.amc", "walk", "a", 120)
    assert row.fields["note"] == "first"


def test_labels_table_without_label_column_is_a_config_error(tmp_path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text("file\tclass\na.amc\twalk\n")
    with pytest.raises(ConfigError, match=r"missing \['label'\]"):
        read_index(table)


def test_cmu_index_lists_the_shared_files(cmu_dir, cmu_index) -> None:
    for row in cmu_index:
        assert (cmu_dir / row.file).is_file(), row.file
    assert {r.label for r in cmu_index} >= {"walk", "run", "jump", "kick", "golf", "skeleton"}


def test_labels_table_with_a_byte_order_mark_and_padded_fields(tmp_path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_bytes(b"\xef\xbb\xbffile\tlabel\r\n a/a_01.amc \trun \r\n\r\n")
    (row,) = read_index(table)
    assert (row.file, row.label) == ("a/a_01.amc", "run")


@pytest.mark.parametrize("row", ["a/a_02.amc\n", "a/a_02.amc\t \n", "\twalk\n"])
def test_a_row_without_file_or_label_names_its_line(tmp_path, row: str) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text("file\tlabel\na/a_01.amc\twalk\n" + row)
    with pytest.raises(ConfigError, match=r"labels.tsv:3: a row needs a file and a label"):
        read_index(table)


def test_the_fps_column_gives_each_file_its_rate(tmp_path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text(
        "file\tlabel\tfps\na/a.asf\tskeleton\tNA\na/a_01.amc\twalk\t60\na/a_02.amc\twalk\t\n"
    )
    assert [r.fps for r in read_index(table)] == [None, 60.0, None]


@pytest.mark.parametrize("fps", ["0", "-60", "fast", "inf"])
def test_an_fps_that_is_no_rate_names_its_line(tmp_path, fps: str) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text(f"file\tlabel\tfps\na/a_01.amc\twalk\t120\na/a_02.amc\twalk\t{fps}\n")
    with pytest.raises(ConfigError, match=r"labels.tsv:3: fps must be a positive number"):
        read_index(table)


def test_the_second_data_folder_lists_its_files_and_rates(cmu_more_dir) -> None:
    more = cmu_more_dir
    rows = read_index(more / "INDEX.tsv")
    trials = [r for r in rows if r.label != "skeleton"]
    assert len(trials) == 62
    assert len({r.subject for r in trials}) == 13
    counts = {c: sum(r.label == c for r in trials) for c in ("walk", "jump", "box", "dance")}
    assert counts == {"walk": 22, "jump": 5, "box": 2, "dance": 33}
    for row in rows:
        assert (more / row.file).is_file(), row.file
    # The salsa subjects were captured at 60 fps, the others at the AMC default.
    assert {r.subject for r in trials if r.fps == 60.0} == {"60", "61"}
    assert all(r.fps in (60.0, 120.0) for r in trials)


def test_start_and_end_give_spans_in_seconds_or_frames(tmp_path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text(
        "file\tlabel\tstart\tend\n"
        "a/a_01.amc\twalk\t\t\n"
        "b/b_01.amc\twalk\t0\t2.5\n"
        "b/b_01.amc\tsit\t2.5s\tNA\n"
        "c/c_01.amc\trun\t120f\t480f\n"
        "c/c_01.amc\tjump\t\t120f\n"
    )
    rows = read_index(table)
    assert rows[0].span is None
    spans = [(r.span.start, r.span.end, r.span.unit) for r in rows[1:] if r.span]
    assert spans == [
        (0.0, 2.5, "s"),
        (2.5, None, "s"),
        (120.0, 480.0, "frames"),
        (None, 120.0, "frames"),
    ]
    assert rows[2].span is not None
    assert rows[2].span.where.endswith("labels.tsv:4")
    # Frame i is at i / rate; a span holds the frames whose time lies in [start, end).
    assert rows[1].span is not None
    assert rows[1].span.frame_range(120.0, 1000) == (0, 300)
    assert rows[2].span.frame_range(120.0, 1000) == (300, 1000)
    assert rows[3].span is not None
    assert rows[3].span.frame_range(60.0, 1000) == (120, 480)


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (
            "b.amc\twalk\t0\t2\nb.amc\tsit\t1.5\t3\n",
            r"labels.tsv:3: b.amc: the span 1.5-3 s overlaps 0-2 s of .*labels.tsv:2",
        ),
        (
            "b.amc\twalk\t0\t\nb.amc\tsit\t10\t12\n",
            r"labels.tsv:3: b.amc: the span 10-12 s overlaps 0-end s",
        ),
        (
            "b.amc\twalk\t\t\nb.amc\tsit\t1\t2\n",
            r"labels.tsv:3: b.amc is listed twice \(as 'walk' and 'sit'\)",
        ),
        (
            "b.amc\twalk\t0\t2\nb.amc\tsit\t240f\t300f\n",
            r"labels.tsv:3: b.amc has spans in seconds and in frames",
        ),
        ("b.amc\twalk\t2\t1\n", r"labels.tsv:2: the span ends \('1'\) at or before it starts"),
        ("b.amc\twalk\t1\t20f\n", r"labels.tsv:2: start and end mix seconds and frames"),
        ("b.amc\twalk\tsoon\t2\n", r"labels.tsv:2: start must be seconds .* got 'soon'"),
        ("b.amc\twalk\t-1\t2\n", r"labels.tsv:2: start must be seconds"),
        ("b.amc\twalk\t0\t2.5f\n", r"labels.tsv:2: end must be seconds"),
    ],
)
def test_spans_that_overlap_or_are_no_spans_name_the_file_and_row(
    tmp_path, rows: str, message: str
) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text("file\tlabel\tstart\tend\n" + rows)
    with pytest.raises(ConfigError, match=message):
        read_index(table)


def test_a_span_past_the_files_stated_length_is_refused(tmp_path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text(
        "file\tlabel\tframes\tfps\tstart\tend\n"
        "b.amc\twalk\t240\t120\t0\t2\n"
        "c.amc\twalk\t240\t120\t0\t2.5\n"
    )
    with pytest.raises(ConfigError, match=r"labels.tsv:3: c.amc: the span 0-2.5 s ends past"):
        read_index(table)
    table.write_text("file\tlabel\tframes\tstart\tend\nb.amc\twalk\t240\t100f\t241f\n")
    with pytest.raises(
        ConfigError,
        match=r"labels.tsv:2: b.amc: the span 100-241 frames ends past the file's end "
        r"\(240 frames\)",
    ):
        read_index(table)
