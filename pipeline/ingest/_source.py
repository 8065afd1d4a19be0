"""Bytes in: open a CSV or CSV.gz, read and check its header, cut the rest into line-aligned chunks.

Every read goes through :class:`Source`, which turns gzip and I/O failures into one-line
:class:`SurveyError`\\ s naming the file. Nothing here knows about columns beyond the header.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline.errors import SurveyError

GZIP_MAGIC = b"\x1f\x8b"
READ_BYTES = 1 << 20  # one read() from the (decompressed) stream


class Source:
    """A binary stream of the file's text, gunzipped if the name ends in ``.gz``."""

    def __init__(self, path: Path, name: str) -> None:
        self.name = name
        if path.is_dir():
            raise SurveyError(name, "is a folder, not a CSV file")
        try:
            with open(path, "rb") as fh:
                magic = fh.read(2)
        except FileNotFoundError:
            raise SurveyError(name, "file not found") from None
        except OSError as exc:
            raise SurveyError(name, f"cannot be read ({exc.strerror or exc})") from None
        self.gzipped = path.name.endswith(".gz")
        if self.gzipped and magic and magic != GZIP_MAGIC:
            raise SurveyError(name, "is not gzip-compressed although its name ends in .gz")
        self.looks_gzipped = magic == GZIP_MAGIC
        self.seekable = not self.gzipped
        self._stream = (pa.input_stream(str(path), compression="gzip") if self.gzipped
                        else pa.OSFile(str(path)))

    def read(self, n: int = READ_BYTES) -> bytes:
        try:
            return self._stream.read(n)
        except OSError as exc:  # pyarrow reports zlib trouble as OSError
            msg = str(exc)
            if "Truncated" in msg:
                raise SurveyError(self.name, "truncated gzip stream: the file ends before its "
                                  "compressed data does (cut short while copying?)") from None
            if self.gzipped:
                raise SurveyError(self.name, f"corrupt gzip data ({msg.strip()})") from None
            raise SurveyError(self.name, f"cannot be read ({msg.strip()})") from None

    def read_at(self, pos: int, n: int) -> bytes:
        """``n`` bytes from offset ``pos`` (plain files only)."""
        self._stream.seek(pos)
        return self.read(n)

    def size(self) -> int:
        return self._stream.size()

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Header:
    names: tuple[str, ...]  # as in the file, spaces stripped; unnamed ones as "(column k)"
    unnamed: tuple[int, ...]  # 1-based positions of columns without a name
    rest: bytes  # what was read past the header line
    data_start: int  # offset of line 2 in the (decompressed) stream


def read_header(src: Source) -> Header:
    """Read up to the first newline and parse the header line (quotes allowed there)."""
    buf = b""
    eof = False
    while b"\n" not in buf:
        if b"\r" in buf.rstrip(b"\r"):  # a CR inside, no LF: lines end in CR alone
            raise SurveyError(src.name, "has CR-only line ends (old Mac style); save it with "
                              "LF or CRLF line ends", row=1)
        block = src.read()
        if not block:
            eof = True
            break
        buf += block
    line, _, rest = buf.partition(b"\n")
    data_start = len(line) + 1
    if line.startswith(b"\xef\xbb\xbf"):  # UTF-8 byte order mark
        line = line[3:]
    line = line.rstrip(b"\r")
    if line.startswith((b"\xff\xfe", b"\xfe\xff")) or b"\x00" in line:
        raise SurveyError(src.name, "is UTF-16 or binary, not UTF-8 text; save it as UTF-8 CSV")
    if not line.strip():
        if eof and not rest.strip():
            raise SurveyError(src.name, "is empty (no header line)")
        raise SurveyError(src.name, "the header line is blank", row=1)
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        hint = " (it looks gzip-compressed: name it .csv.gz)" if src.looks_gzipped else ""
        raise SurveyError(src.name, f"the header is not UTF-8 text (byte 0x{line[exc.start]:02x})"
                          f"{hint}; save the file as UTF-8", row=1) from None
    try:
        fields = [f.strip() for f in next(csv.reader([text]))]
    except csv.Error as exc:
        raise SurveyError(src.name, f"the header line is not CSV ({exc})", row=1) from None
    unnamed = tuple(i + 1 for i, f in enumerate(fields) if not f)
    names = tuple(f or f"(column {i + 1})" for i, f in enumerate(fields))
    return Header(names, unnamed, rest, data_start)


def chunks(src: Source, header: Header, chunk_bytes: int) -> Iterator[bytes]:
    """Line-aligned pieces of the data of about ``chunk_bytes`` each (the last may lack its
    newline). A line longer than ``chunk_bytes`` makes one longer chunk, never a split line."""
    if src.seekable:
        yield from _seek_chunks(src, header.data_start, chunk_bytes)
    else:
        yield from _stream_chunks(src, header.rest, chunk_bytes)


def _seek_chunks(src: Source, pos: int, chunk_bytes: int) -> Iterator[bytes]:
    """Plain files: find each chunk's last newline with a small probe read, then read the
    chunk exactly, so no chunk is ever copied."""
    size = src.size()
    while pos < size:
        end = min(pos + chunk_bytes, size)
        while end < size:
            probe = src.read_at(end, 1 << 16)
            k = probe.find(b"\n")
            end = min(end + (k + 1 if k >= 0 else len(probe)), size)
            if k >= 0 or not probe:
                break
        yield src.read_at(pos, end - pos)
        pos = end


def _stream_chunks(src: Source, carry: bytes, chunk_bytes: int) -> Iterator[bytes]:
    """Gzip streams: one read per chunk, one copy to prepend the partial line carried over."""
    while True:
        block = src.read(max(chunk_bytes - len(carry), 1))
        while block and block.rfind(b"\n") < 0:  # no line end yet: a very long line
            more = src.read(max(chunk_bytes, READ_BYTES))
            if not more:
                break
            block += more
        if not block:
            if carry:
                yield carry
            return
        cut = block.rfind(b"\n") + 1
        if cut == 0:  # end of file inside the line
            yield carry + block
            return
        yield b"".join((carry, memoryview(block)[:cut])) if carry or cut < len(block) else block
        carry = block[cut:]


def bytes_per_line(sample: bytes, header_len: int) -> float:
    """Mean line length of the first lines after the header (for sizing chunks)."""
    sample = sample[: 1 << 16]
    n = sample.count(b"\n")
    return max(len(sample) / n, 8.0) if n else float(max(header_len, 8))
