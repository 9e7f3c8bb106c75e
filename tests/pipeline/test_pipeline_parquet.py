"""Parquet helpers: one row group per write, strict schemas on both sides, byte-identical files."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from lptpipe.pipeline.errors import SchemaMismatchError, WorkFileError
from lptpipe.pipeline.parquet_io import (
    RowGroupReader,
    RowGroupWriter,
    column_numpy,
    footer_problem,
    parquet_row_count,
    parquet_row_groups,
    parquet_schema,
)

SCHEMA = pa.schema([("label", pa.uint16()), ("range", pa.float32()), ("xyz", pa.list_(pa.float32(), 3))])


def triplets(seed: int = 0, sizes: tuple[int, ...] = (50, 0, 17, 33)) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        {
            "label": rng.integers(0, 17000, size=n).astype(np.uint16),
            "range": rng.uniform(0, 80, size=n).astype(np.float32),
            "xyz": rng.normal(size=(n, 3)).astype(np.float32),
        }
        for n in sizes
    ]


def write(path, groups, schema=SCHEMA):
    with RowGroupWriter(path, schema) as out:
        for group in groups:
            out.write(group)
    return out


def test_each_write_is_one_row_group_and_reads_back_exactly(tmp_path):
    groups = triplets()
    out = write(tmp_path / "a.parquet", groups)
    assert (out.row_groups, out.rows) == (4, 100)
    assert parquet_row_count(tmp_path / "a.parquet") == 100
    assert parquet_row_groups(tmp_path / "a.parquet") == 4
    with RowGroupReader(tmp_path / "a.parquet", SCHEMA) as reader:
        assert reader.num_row_groups == 4 and reader.num_rows == 100
        assert [reader.row_group_rows(i) for i in range(4)] == [50, 0, 17, 33]
        for group, table in zip(groups, reader.iter_row_groups(), strict=True):
            for name in SCHEMA.names:
                np.testing.assert_array_equal(column_numpy(table, name), group[name])
        third = reader.read_row_group(2, columns=["xyz"])
        assert third.column_names == ["xyz"]
        assert column_numpy(third, "xyz").shape == (17, 3)
        with pytest.raises(WorkFileError, match="row group 4 does not exist \\(4 row groups\\)"):
            reader.read_row_group(4)
        with pytest.raises(ValueError, match="no column 'intensity'"):
            reader.read_row_group(0, columns=["intensity"])


def test_same_rows_give_byte_identical_files(tmp_path):
    write(tmp_path / "a.parquet", triplets(seed=3))
    write(tmp_path / "b.parquet", triplets(seed=3))
    write(tmp_path / "c.parquet", triplets(seed=4))
    a = (tmp_path / "a.parquet").read_bytes()
    assert a == (tmp_path / "b.parquet").read_bytes()
    assert a != (tmp_path / "c.parquet").read_bytes()


def test_arrow_tables_are_accepted_when_their_schema_matches(tmp_path):
    groups = triplets(sizes=(5,))
    table = pa.table({"label": groups[0]["label"], "range": groups[0]["range"],
                      "xyz": pa.FixedSizeListArray.from_arrays(pa.array(groups[0]["xyz"].ravel()), 3)})
    write(tmp_path / "t.parquet", [table])
    write(tmp_path / "d.parquet", groups)
    assert (tmp_path / "t.parquet").read_bytes() == (tmp_path / "d.parquet").read_bytes()
    with pytest.raises(TypeError, match="column 'range' has type double, expected float"):
        write(tmp_path / "bad.parquet", [table.set_column(1, "range", pa.array(groups[0]["range"], pa.float64()))])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda g: {**g, "range": g["range"].astype(np.float64)},
         "column 'range': got float64 (double), the schema says float"),
        (lambda g: {**g, "label": g["label"].astype(np.int64)}, "column 'label': got int64"),
        (lambda g: {k: v for k, v in g.items() if k != "xyz"}, "missing ['xyz']"),
        (lambda g: {**g, "extra": g["range"]}, "unexpected ['extra']"),
        (lambda g: {**g, "xyz": g["xyz"][:, :2]}, "column 'xyz': expected an (N, 3) array"),
        (lambda g: {**g, "range": g["range"][:-1]}, "columns have different lengths"),
    ],
)
def test_writer_refuses_columns_that_do_not_fit_instead_of_casting(tmp_path, change, message):
    group = triplets(sizes=(6,))[0]
    with pytest.raises(TypeError) as info, RowGroupWriter(tmp_path / "x.parquet", SCHEMA) as out:
        out.write(change(group))
    assert "row group 0" in str(info.value) and message in str(info.value)


def test_reader_names_file_column_expected_and_found(tmp_path):
    path = tmp_path / "old.parquet"
    write(path, triplets(sizes=(4,)))
    expected = pa.schema([("label", pa.uint32()), ("range", pa.float32()), ("xyz", pa.list_(pa.float32(), 3)),
                          ("instance", pa.uint16())])
    with pytest.raises(SchemaMismatchError) as info:
        RowGroupReader(path, expected)
    text = str(info.value)
    assert text.startswith(f"{path}: schema mismatch")
    assert "column 'label' has type uint16, expected uint32" in text
    assert "column 'instance' is missing (expected uint16)" in text
    fewer = pa.schema([("label", pa.uint16()), ("xyz", pa.list_(pa.float32(), 3))])
    with pytest.raises(SchemaMismatchError, match="unexpected column 'range' \\(float\\)"):
        RowGroupReader(path, fewer)
    reordered = pa.schema([SCHEMA.field("range"), SCHEMA.field("label"), SCHEMA.field("xyz")])
    with pytest.raises(SchemaMismatchError, match="columns are in order"):
        RowGroupReader(path, reordered)


def test_unreadable_files_are_work_file_errors(tmp_path):
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(WorkFileError, match=r"junk\.parquet: corrupt Parquet \(.*\); rerun with --from junk$"):
        RowGroupReader(junk, SCHEMA)
    with pytest.raises(WorkFileError, match=r"junk\.parquet: corrupt Parquet \(.*\); rerun with --from junk$"):
        parquet_schema(junk)
    with pytest.raises(WorkFileError, match=r"absent\.parquet: not found"):
        parquet_row_count(tmp_path / "absent.parquet")


def test_footer_problem_reads_the_footer_only(tmp_path):
    path = tmp_path / "a.parquet"
    write(path, triplets())
    assert footer_problem(path, 100) is None and footer_problem(path, None) is None
    assert footer_problem(path, 99) == "its footer says 100 rows, the manifest recorded 99"
    size = path.stat().st_size
    with path.open("r+b") as f:  # garbage over the leading magic and first page: the footer cannot tell
        f.write(b"\xff" * 64)
    assert footer_problem(path, 100) is None
    path.write_bytes(path.read_bytes()[: size - 1])
    assert footer_problem(path, 100).startswith("Parquet magic bytes not found in footer")
    path.write_bytes(b"")
    assert footer_problem(path, 0) == "Parquet file size is 0 bytes"


def test_a_writer_with_no_writes_leaves_an_empty_valid_file(tmp_path):
    write(tmp_path / "empty.parquet", [])
    with RowGroupReader(tmp_path / "empty.parquet", SCHEMA) as reader:
        assert (reader.num_row_groups, reader.num_rows) == (0, 0)
        assert list(reader.iter_row_groups()) == []


def test_every_bit_flipped_in_the_pages_is_an_error_never_other_values(tmp_path):
    path = tmp_path / "a.parquet"
    groups = triplets(sizes=(300,))
    write(path, groups)
    data = path.read_bytes()
    footer = int.from_bytes(data[-8:-4], "little") + 8  # the footer, its length and the closing magic
    caught = 0
    for position in range(4, len(data) - footer, 3):  # every third byte of the column chunks keeps it fast
        broken = bytearray(data)
        broken[position] ^= 0x10
        path.write_bytes(bytes(broken))
        with RowGroupReader(path, SCHEMA) as reader:
            try:
                table = reader.read_row_group(0)
            except WorkFileError as e:
                assert "a.parquet: corrupt Parquet in row group 0 (" in str(e)
                caught += 1
                continue
        # A flip the reader lets through must leave the values as written (a page header field no read uses).
        for name in SCHEMA.names:
            np.testing.assert_array_equal(column_numpy(table, name), groups[0][name])
    assert caught > 0.95 * len(range(4, len(data) - footer, 3))
