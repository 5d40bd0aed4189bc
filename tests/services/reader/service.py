"""A test service that reads files from its bound ``data`` dataset."""

from __future__ import annotations

import os
from pathlib import Path

from brass import Bool, Service, String, data_resource, input, output


@data_resource("data", type="binary")
class Reader(Service):
    @input(String, "path")
    @output(String, "text")
    def read(self, path: str) -> str:
        """The text of a file of the dataset."""
        return Path(self.data_resources["data"].get_file_path_for(path)).read_text()

    @input(String, "path")
    @output(Bool, "exists")
    @output(Bool, "writable_bits")
    def where(self, path: str) -> tuple[bool, bool]:
        """Whether the file exists, and whether any write permission bit is set on it."""
        full = self.data_resources["data"].get_file_path_for(path)
        return os.path.exists(full), bool(os.stat(full).st_mode & 0o222)
