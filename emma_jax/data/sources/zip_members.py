"""Zip members of files we did not write, read only within caps checked before reading.

`zipfile` stops a member's stream at the uncompressed size its header declares and checks the
CRC at the end, so a member that passes `member_problem` cannot expand past `max_bytes`.
"""

from __future__ import annotations

import zipfile

READABLE_COMPRESSION = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}


def member_problem(info: zipfile.ZipInfo, *, max_bytes: int) -> str | None:
    """Why the member must not be read (compression, declared size), or None if it may."""
    if info.compress_type not in READABLE_COMPRESSION:
        return f"member {info.filename} uses compression method {info.compress_type}; expected stored or deflated"
    if info.file_size > max_bytes:
        return f"member {info.filename} declares {info.file_size} bytes uncompressed, over the cap of {max_bytes}"
    if info.flag_bits & 0x1:
        return f"member {info.filename} is encrypted"
    return None


def read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    """The bytes of a member that passed `member_problem`; a short or corrupt member raises."""
    with archive.open(info) as stream:
        data = stream.read(info.file_size)
    if len(data) != info.file_size:
        raise zipfile.BadZipFile(f"member {info.filename} holds {len(data)} of its {info.file_size} bytes")
    return data
