"""Stage outputs as Parquet: one row group per triplet (or keyframe), written and read one at a time.

Same rows give byte-identical files: the writer options are fixed here (zstd at a fixed level,
dictionary encoding, statistics, format 2.6), Parquet stores no timestamps, and the only metadata
is the Arrow schema and pyarrow's `created_by` string, so files are identical for a given pyarrow.
Schemas are strict in both directions: a writer refuses arrays of another dtype rather than cast them
silently, and a reader refuses a file whose columns or types differ from what it expects. Every page carries
a CRC that every read checks, so changed bytes are an error, never other labels (files written before the
CRCs were added have none, and read as before).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lptpipe.pipeline.errors import SchemaMismatchError, WorkFileError

WRITE_OPTIONS: dict[str, Any] = {
    "version": "2.6",
    "compression": "zstd",
    "compression_level": 3,
    "use_dictionary": True,
    "write_statistics": True,
    "data_page_version": "1.0",
    "store_schema": True,
    # A CRC per page: without one, 97 % of single-bit flips inside a zstd page decode to other values
    # without any error (measured on a 2000-row file); with it, every one is caught on read.
    "write_page_checksum": True,
}

Columns = Mapping[str, Any] | pa.Table | pa.RecordBatch


def column_array(values: Any, field: pa.Field) -> pa.Array:
    """A numpy array (1-D, or 2-D for a fixed_size_list column) as an Arrow array of exactly `field`'s type."""
    if isinstance(values, pa.Array | pa.ChunkedArray):
        if not values.type.equals(field.type):
            raise TypeError(f"column {field.name!r}: got {values.type}, the schema says {field.type}")
        return values
    array = np.asarray(values)
    target = field.type
    if pa.types.is_fixed_size_list(target):
        width = target.list_size
        if array.ndim != 2 or array.shape[1] != width:
            raise TypeError(f"column {field.name!r}: expected an (N, {width}) array, got shape {array.shape}")
        flat = column_array(np.ascontiguousarray(array).reshape(-1), pa.field(field.name, target.value_type))
        return pa.FixedSizeListArray.from_arrays(flat, width)
    if array.ndim != 1:
        raise TypeError(f"column {field.name!r}: expected a 1-D array, got shape {array.shape}")
    if array.dtype.kind in "biuf":
        found = pa.from_numpy_dtype(array.dtype)
        if not found.equals(target):
            raise TypeError(f"column {field.name!r}: got {array.dtype} ({found}), the schema says {target}")
        return pa.array(array, type=target)
    return pa.array(array.tolist(), type=target)


def table_from_columns(columns: Columns, schema: pa.Schema) -> pa.Table:
    """`columns` (name -> array, or an Arrow table/batch) as a table of exactly `schema`."""
    if isinstance(columns, pa.RecordBatch):
        columns = pa.Table.from_batches([columns])
    if isinstance(columns, pa.Table):
        problems = schema_problems(columns.schema, schema)
        if problems:
            raise TypeError("; ".join(problems))
        return pa.Table.from_arrays(columns.columns, schema=schema)
    names = set(columns)
    missing = [f.name for f in schema if f.name not in names]
    extra = sorted(names - set(schema.names))
    if missing or extra:
        raise TypeError(f"columns do not match the schema: missing {missing}, unexpected {extra}")
    arrays = [column_array(columns[f.name], f) for f in schema]
    lengths = {len(a) for a in arrays}
    if len(lengths) > 1:
        raise TypeError(f"columns have different lengths: {dict(zip(schema.names, map(len, arrays), strict=True))}")
    return pa.Table.from_arrays(arrays, schema=schema)


def schema_problems(found: pa.Schema, expected: pa.Schema) -> list[str]:
    problems = []
    found_types = {f.name: f.type for f in found}
    for f in expected:
        if f.name not in found_types:
            problems.append(f"column {f.name!r} is missing (expected {f.type})")
        elif not found_types[f.name].equals(f.type):
            problems.append(f"column {f.name!r} has type {found_types[f.name]}, expected {f.type}")
    extra = [name for name in found.names if name not in expected.names]
    problems += [f"unexpected column {name!r} ({found_types[name]})" for name in extra]
    if not problems and found.names != expected.names:
        problems.append(f"columns are in order {found.names}, expected {expected.names}")
    return problems


def check_schema(path: str | Path, found: pa.Schema, expected: pa.Schema) -> None:
    problems = schema_problems(found, expected)
    if problems:
        raise SchemaMismatchError(path, "schema mismatch: " + "; ".join(problems))


class RowGroupWriter:
    """Streams a stage's output: every write() appends exactly one row group (possibly empty).

    with RowGroupWriter(ctx.output, SCHEMA) as out:
        for triplet in ...:
            out.write({"x": xs, "label": labels})
    """

    def __init__(self, path: str | Path, schema: pa.Schema) -> None:
        self.path = Path(path)
        self.schema = schema
        self.row_groups = 0
        self.rows = 0
        self._writer: pq.ParquetWriter | None = pq.ParquetWriter(self.path, schema, **WRITE_OPTIONS)

    def write(self, columns: Columns) -> None:
        if self._writer is None:
            raise ValueError(f"{self.path}: writer is closed")
        try:
            table = table_from_columns(columns, self.schema)
        except TypeError as e:
            raise TypeError(f"{self.path}: row group {self.row_groups}: {e}") from None
        # row_group_size = the whole table, so one write is one row group, whatever its length.
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self.row_groups += 1
        self.rows += table.num_rows

    def close(self) -> None:
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        writer.close()
        written = pq.ParquetFile(self.path).metadata.num_row_groups
        if written != self.row_groups:
            raise WorkFileError(self.path, f"{self.row_groups} writes became {written} row groups; "
                                           "a row group is too large for this pyarrow")

    def __enter__(self) -> RowGroupWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        if kind is None:
            self.close()
        elif self._writer is not None:
            # Failing anyway: close the file handle; the runner deletes the temporary file.
            self._writer.close()
            self._writer = None


# What pyarrow raises for a file that is not the Parquet it should be: ArrowInvalid for a missing or
# truncated footer, OSError for a garbled footer or a page that does not decompress.
READ_ERRORS = (pa.ArrowException, OSError)


def rerun_hint(path: Path) -> str:
    """How to rebuild a stage output: the runner names it <stage>.parquet (<stage>.parquet.tmp while written)."""
    return f"rerun with --from {path.name.split('.')[0]}"


def _one_line(error: BaseException) -> str:
    # pyarrow's messages can end in newlines; a WorkFileError is printed as one line.
    return " ".join(str(error).split()) or type(error).__name__


def access_error(path: Path, error: PermissionError) -> WorkFileError:
    """The error for a file this process may not open. Its bytes may be intact, so it is not called corrupt and
    is not rebuilt (a rebuild would replace work that may be good): the permissions are what to fix."""
    return WorkFileError(path, f"cannot be read ({_one_line(error)}); fix its permissions, or those of the work "
                               "dir, and run again")


def corrupt_file_error(path: Path, error: BaseException, where: str = "") -> WorkFileError:
    """The error for a stage output pyarrow cannot read: names the file, the problem and the stage to rerun."""
    if isinstance(error, FileNotFoundError):
        return WorkFileError(path, "not found")
    if isinstance(error, PermissionError):
        return access_error(path, error)
    return WorkFileError(path, f"corrupt Parquet{where} ({_one_line(error)}); {rerun_hint(path)}")


def _open(path: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path, page_checksum_verification=True)
    except READ_ERRORS as e:
        raise corrupt_file_error(path, e) from None


class RowGroupReader:
    """Reads a stage output after checking its schema; row group i is triplet (or keyframe) i."""

    def __init__(self, path: str | Path, schema: pa.Schema) -> None:
        self.path = Path(path)
        self.schema = schema
        self._file = _open(self.path)
        check_schema(self.path, self._file.schema_arrow, schema)

    @property
    def num_row_groups(self) -> int:
        return self._file.metadata.num_row_groups

    @property
    def num_rows(self) -> int:
        return self._file.metadata.num_rows

    def row_group_rows(self, index: int) -> int:
        self._check_index(index)
        return self._file.metadata.row_group(index).num_rows

    def read_row_group(self, index: int, columns: Sequence[str] | None = None) -> pa.Table:
        self._check_index(index)
        self._check_columns(columns)
        try:
            return self._file.read_row_group(index, columns=list(columns) if columns is not None else None)
        except READ_ERRORS as e:
            # The footer was fine (the file opened) but the pages are not: bytes changed inside the file.
            raise corrupt_file_error(self.path, e, f" in row group {index}") from None

    def iter_row_groups(self, columns: Sequence[str] | None = None) -> Iterator[pa.Table]:
        """One row group at a time, in order: memory stays bounded by the largest row group."""
        for index in range(self.num_row_groups):
            yield self.read_row_group(index, columns)

    def __iter__(self) -> Iterator[pa.Table]:
        return self.iter_row_groups()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> RowGroupReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_index(self, index: int) -> None:
        if not 0 <= index < self.num_row_groups:
            raise WorkFileError(self.path, f"row group {index} does not exist ({self.num_row_groups} row groups)")

    def _check_columns(self, columns: Sequence[str] | None) -> None:
        unknown = [c for c in columns or () if c not in self.schema.names]
        if unknown:
            raise ValueError(f"{self.path}: no column {unknown[0]!r}; columns are {self.schema.names}")


def parquet_row_count(path: str | Path) -> int:
    """Rows in a Parquet file, from its footer (reads no data)."""
    return _open(Path(path)).metadata.num_rows


def parquet_schema(path: str | Path) -> pa.Schema:
    """The Arrow schema of a Parquet file, with its key-value metadata, from its footer (reads no data)."""
    path = Path(path)
    try:
        return pq.read_schema(path)
    except READ_ERRORS as e:
        raise corrupt_file_error(path, e) from None


def footer_problem(path: str | Path, rows: int | None) -> str | None:
    """Why a finished output is not the file its manifest entry recorded, judged from the footer alone
    (cheap: reads no data), or None when the footer is readable and holds `rows` rows (any, if None).

    A truncated or overwritten file has no readable footer; a file with another row count is not the
    one the stage wrote. Bytes changed inside the pages pass: only reading the data (RowGroupReader, which
    checks each page's CRC) finds those. A file this process may not open is not judged: that raises
    WorkFileError (access_error), since calling it damaged would have it rebuilt over what may be good work."""
    try:
        found = pq.read_metadata(path).num_rows
    except PermissionError as e:
        raise access_error(Path(path), e) from None
    except READ_ERRORS as e:
        return _one_line(e)
    if rows is not None and found != rows:
        return f"its footer says {found} rows, the manifest recorded {rows}"
    return None


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes, read once in chunks (hex)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def content_problem(path: str | Path, sha256: str | None) -> str | None:
    """Why a finished output's bytes are not those its stage wrote (reads the whole file), or None when they have
    the recorded sha256, or when none was recorded (an output of an older lptpipe: unverified, trusted).

    Catches what footer_problem cannot: any byte changed inside the pages. As there, a file this process may not
    open raises WorkFileError (access_error) rather than be called damaged."""
    if sha256 is None:
        return None
    path = Path(path)
    try:
        found = file_sha256(path)
    except PermissionError as e:
        raise access_error(path, e) from None
    except FileNotFoundError:
        return "not found"
    except OSError as e:  # EIO: the disk cannot give the bytes back
        return f"cannot be read ({_one_line(e)})"
    if found != sha256:
        return f"its sha256 is {found[:16]}..., not the {sha256[:16]}... recorded when it was written"
    return None


def parquet_row_groups(path: str | Path) -> int:
    return _open(Path(path)).metadata.num_row_groups


def column_numpy(table: pa.Table, name: str) -> np.ndarray:
    """A column as numpy: 1-D for a primitive column, (N, k) for a fixed_size_list<k> column."""
    column = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        width = column.type.list_size
        return column.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    return column.to_numpy(zero_copy_only=False)
