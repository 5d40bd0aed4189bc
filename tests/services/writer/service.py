"""A test service that writes to its writable ``store`` dataset."""

from __future__ import annotations

import os
import time
from pathlib import Path

from brass import Float, List, Service, String, data_resource, input, output


@data_resource("store", type="binary", mode="rw")
class Writer(Service):
    @input(String, "path")
    @input(String, "text")
    @input(Float, "pause_s", default=0.0)
    @output(String, "text", doc="the file's text after the append")
    def append(self, path: str, text: str, pause_s: float = 0.0) -> str:
        """Append ``text`` to a file (read, pause, write: a lost update if two overlapped)."""
        full = Path(self.data_resources["store"].get_file_path_for(path))
        before = full.read_text() if full.exists() else ""
        time.sleep(pause_s)
        full.write_text(before + text)
        return before + text

    @input(String, "path")
    @input(String, "text")
    @output(String, "text")
    def append_then_fail(self, path: str, text: str) -> str:
        """Write, then fail: the write must not be committed."""
        with open(self.data_resources["store"].get_file_path_for(path), "a") as f:
            f.write(text)
        raise RuntimeError("failing on purpose after writing")

    @input(String, "path")
    @output(List(String), "files")
    def remove(self, path: str) -> list[str]:
        """Delete a file; the files left."""
        self.data_resources["store"].remove(path)
        return self.data_resources["store"].list()

    @output(List(String), "files")
    def read_only(self) -> list[str]:
        """Only look: no version is made."""
        store = self.data_resources["store"]
        for path in store.list():
            Path(store.get_file_path_for(path)).read_bytes()
        return store.list()

    @output(String, "text")
    def link_out(self) -> str:
        """Leave a symbolic link in the dataset: refused at commit."""
        os.symlink("/etc/hostname", self.data_resources["store"].get_file_path_for("/host"))
        return "linked"
