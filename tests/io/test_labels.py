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
