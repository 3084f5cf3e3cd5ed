"""Labelled files: labels tables and class folders, one or several, at each file's rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motiond.errors import ConfigError
from motiond.io.labels import read_index
from motiond.io.loader import load_motion
from motiond.trainer.labelled import LabelledFile, by_file, find_labelled, load_items

pytestmark = pytest.mark.data


def test_labels_table_skips_skeletons_and_filters_classes(cmu_dir: Path) -> None:
    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["golf", "walk"])
    assert {it.label for it in items} == {"golf", "walk"}
    assert [it.label for it in items] == sorted(
        (it.label for it in items), key=["golf", "walk"].index
    )
    assert all(it.path.suffix == ".amc" and it.path.is_file() for it in items)
    assert {it.group for it in items if it.label == "golf"} == {"64"}  # the subject column
    everything = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", exclude=["box"])
    assert "skeleton" not in {it.label for it in everything}
    assert "box" not in {it.label for it in everything}
    with pytest.raises(ConfigError, match="no files"):
        find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["swim"])
    with pytest.raises(ConfigError, match="no such class"):
        find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", exclude=["swim"])


def test_one_folder_per_class(cmu_dir: Path, tmp_path: Path) -> None:
    for label, files in {
        "walk": ["35/35_01.amc"],
        "golf": ["64/64_01.amc", "64/64_02.amc"],
    }.items():
        for f in files:
            src = cmu_dir / f
            dst = tmp_path / label / src.parent.name
            dst.mkdir(parents=True, exist_ok=True)
            (dst / src.name).symlink_to(src)
            asf = src.parent / f"{src.parent.name}.asf"
            if not (dst / asf.name).exists():
                (dst / asf.name).symlink_to(asf)
    items = find_labelled(tmp_path)
    assert sorted((it.label, it.path.name) for it in items) == [
        ("golf", "64_01.amc"),
        ("golf", "64_02.amc"),
        ("walk", "35_01.amc"),
    ]
    assert load_motion(items[0].path).n_frames > 0  # the skeleton beside it is found


def test_a_file_listed_twice_is_refused(cmu_dir: Path, tmp_path: Path) -> None:
    table = tmp_path / "labels.tsv"
    table.write_text("file\tlabel\n16/16_15.amc\twalk\n09/09_01.amc\trun\n16/16_15.amc\trun\n")
    with pytest.raises(ConfigError, match=r"16/16_15.amc is listed twice \(as 'walk' and 'run'\)"):
        find_labelled(cmu_dir, table)


def test_two_data_folders_train_as_one_with_their_rates(cmu_dir: Path, cmu_more_dir: Path) -> None:
    tables = [cmu_dir / "INDEX.tsv", cmu_more_dir / "INDEX.tsv"]
    both = find_labelled(None, tables)
    one = find_labelled(cmu_dir, tables[0])
    more = find_labelled(cmu_more_dir, tables[1])
    assert both == one + more
    assert both == find_labelled([cmu_dir, cmu_more_dir], tables)
    salsa = [it for it in more if it.group in {"60", "61"}]
    assert salsa
    assert {it.frame_rate for it in salsa} == {60.0}
    # The table's rate is what the motion is read at: 60 fps trials last their real time.
    motion = salsa[0].load()
    assert motion.frame_rate == 60.0
    assert {it.frame_rate for it in one} == {120.0}


def test_tables_and_folders_must_pair_up_and_name_a_file_once(
    cmu_dir: Path, cmu_more_dir: Path
) -> None:
    tables = [cmu_dir / "INDEX.tsv", cmu_more_dir / "INDEX.tsv"]
    with pytest.raises(ConfigError, match="2 labels tables for 1 data folders"):
        find_labelled([cmu_dir], tables)
    with pytest.raises(ConfigError, match=r"is listed twice.*two tables or folders"):
        find_labelled(None, [tables[0], tables[0]])


def test_a_listed_file_is_read_at_its_tables_rate(tmp_path: Path, cmu_dir: Path) -> None:
    row = next(r for r in read_index(cmu_dir / "INDEX.tsv") if r.label == "walk")
    table = tmp_path / "labels.tsv"
    table.write_text(f"file\tlabel\tfps\n{row.file}\twalk\t60\n")
    (item,) = find_labelled(cmu_dir, table)
    at_120 = LabelledFile(item.path, "walk", "x").load()
    at_60 = item.load()
    assert (at_120.frame_rate, at_60.frame_rate) == (120.0, 60.0)
    np.testing.assert_array_equal(at_60.frames, at_120.frames)


def test_no_folder_and_no_table_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="no data folder: give --data DIR, or --labels TSV"):
        find_labelled(None, None)


def test_rows_with_spans_are_items_that_stand_for_their_part(cmu_dir: Path, tmp_path: Path) -> None:
    walk = next(r for r in read_index(cmu_dir / "INDEX.tsv") if r.label == "walk")
    table = tmp_path / "labels.tsv"
    table.write_text(
        "file\tlabel\tstart\tend\n"
        f"{walk.file}\tsit\t1\t3\n"
        f"{walk.file}\twalk\t0\t0.5\n"
        f"{walk.file}\trun\t99\t100\n"
    )
    sit, first, late = find_labelled(cmu_dir, table)
    assert (sit.label, first.label) == ("sit", "walk")
    assert str(first) == f"{first.path}[0-0.5 s]"
    whole = first.load_file()
    np.testing.assert_array_equal(first.load().frames, whole.frames[:60])
    np.testing.assert_array_equal(sit.load().frames, whole.frames[120:360])
    assert [it.label for it in by_file([sit, first])[first.path]] == ["walk", "sit"]
    loaded = load_items([sit, first], {first.path: whole})
    assert loaded[sit].n_frames == 240
    # Past the file's end: the error names the file and the table's row.
    with pytest.raises(
        ConfigError, match=rf"labels.tsv:4: {late.path}: the span 99-100 s ends past"
    ):
        late.load()


def test_two_tables_naming_one_file_are_refused_even_with_spans(
    cmu_dir: Path, tmp_path: Path
) -> None:
    walk = next(r for r in read_index(cmu_dir / "INDEX.tsv") if r.label == "walk")
    a, b = tmp_path / "a.tsv", tmp_path / "b.tsv"
    a.write_text(f"file\tlabel\tstart\tend\n{walk.file}\twalk\t0\t1\n")
    b.write_text(f"file\tlabel\tstart\tend\n{walk.file}\tsit\t2\t3\n")
    assert len(find_labelled(cmu_dir, a)) == 1
    with pytest.raises(ConfigError, match="two tables or folders name one file"):
        find_labelled([cmu_dir, cmu_dir], [a, b])
