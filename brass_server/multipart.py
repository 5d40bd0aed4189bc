"""Calls as ``multipart/form-data`` (a web form's submission, ``curl -F``): each input a part.

What a part becomes depends on the input it fills (the method's spec says):
- ``Bytes``: the part's bytes as they are;
- ``Image``: a PNG or JPEG file decoded (Pillow) to a uint8 array, HxW (grey) or HxWx3/4;
- an array type (``Array``, ``Pose``, ``PointCloud``, ``Polygon``): a ``.npy`` file (read
  without pickles), or the array as JSON text;
- anything else: JSON text, or the text itself when it is not JSON (as a form's fields are).

An empty part for an optional input is None (a form's file input left empty sends one).

``_datasets`` is a JSON part, as in a JSON body. The body is read under the call route's limit
like any other; a bad part is a 400 naming its input.
"""

from __future__ import annotations

import io
import re
from typing import Any

import numpy as np
import tornado.httputil
from PIL import Image, UnidentifiedImageError

from brass import codecs, ros
from brass.errors import InputError, MalformedBody
from brass.spec import MethodSpec
from brass.types import Array, OptionalOf

__all__ = ["MULTIPART", "Parts", "RosBody"]

MULTIPART = "multipart/form-data"
#: The most pixels an uploaded image may decode to (its file is bounded by the body limit;
#: what it decodes to is bounded here: a small PNG can hold gigapixels of zeros).
MAX_IMAGE_PIXELS = 50_000_000
_BOUNDARY = re.compile(r'boundary=(?:"([^"]+)"|([^\s;]+))', re.IGNORECASE)


def _param(content_type: str, name: str) -> str | None:
    """A media type's parameter (``type`` of ``application/x-ros2-cdr; type=...``)."""
    found = re.search(rf'(?:^|;)\s*{name}=(?:"([^"]*)"|([^\s;]+))', content_type, re.IGNORECASE)
    return None if found is None else (found.group(1) or found.group(2))


_NPY_MAGIC = b"\x93NUMPY"


class Parts:
    """A multipart body, parsed; ``inputs`` turns it into a method's inputs."""

    def __init__(self, fields: dict[str, bytes], files: dict[str, tornado.httputil.HTTPFile]):
        self.fields, self.files = fields, files

    @classmethod
    def parse(cls, body: bytes, content_type: str) -> Parts:
        found = _BOUNDARY.search(content_type)
        if found is None:
            raise MalformedBody("a multipart/form-data body needs its boundary in Content-Type")
        boundary = (found.group(1) or found.group(2)).encode("latin-1")
        arguments: dict[str, list[bytes]] = {}
        files: dict[str, list[tornado.httputil.HTTPFile]] = {}
        try:
            tornado.httputil.parse_multipart_form_data(boundary, body, arguments, files)
        except tornado.httputil.HTTPInputError as exc:
            raise MalformedBody(f"invalid multipart/form-data: {exc}") from None
        for name in arguments.keys() | files.keys():
            if len(arguments.get(name, [])) + len(files.get(name, [])) > 1:
                raise InputError(name, "given in more than one part")
        return cls(
            {name: values[0] for name, values in arguments.items()},
            {name: parts[0] for name, parts in files.items()},
        )

    def inputs(self, method: MethodSpec) -> dict[str, Any]:
        """Each part as the input it fills (see the module docstring); unknown names are
        left for the method's own validation to name."""
        types = {spec.name: spec.type for spec in method.inputs}
        decoded: dict[str, Any] = {}
        for name, data in self.fields.items():
            decoded[name] = _part(name, data, types.get(name), None)
        for name, file in self.files.items():
            decoded[name] = _part(name, file.body, types.get(name), file)
        return decoded


def _part(name: str, data: bytes, kind: Any, file: tornado.httputil.HTTPFile | None) -> Any:
    if isinstance(kind, OptionalOf):
        if not data:  # a form's file input left empty, or an empty field: none given
            return None
        kind = kind.inner
    what = getattr(kind, "kind", None)
    if file is not None and file.content_type.lower().startswith(ros.ROS_CDR):
        type_name = _param(file.content_type, "type")
        if type_name is None:
            raise InputError(name, f"a {ros.ROS_CDR} part needs its message type: ;type=...")
        return ros.decode(data, ros.message_type(type_name, name), name)
    if what == "bytes":
        return data
    if what == "image" and file is not None:
        return _image(name, data)
    if isinstance(kind, Array) and (
        data.startswith(_NPY_MAGIC) or (file is not None and file.filename.endswith(".npy"))
    ):
        return _npy(name, data)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(name, "a binary part where text (or JSON) is expected") from None
    try:
        return codecs.decode(data, codecs.JSON)
    except MalformedBody:
        return text


def _image(name: str, data: bytes) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as opened:
            image: Image.Image = opened
            if image.format not in ("PNG", "JPEG"):
                raise InputError(name, f"expected a PNG or JPEG image, got {image.format}")
            width, height = image.size
            if width * height > MAX_IMAGE_PIXELS:
                raise InputError(
                    name, f"the image is {width}x{height}: over {MAX_IMAGE_PIXELS:,} pixels"
                )
            if image.mode.startswith(("I", "F")):  # 16- or 32-bit: not for an 8-bit input
                raise InputError(name, f"expected an 8-bit image, got mode {image.mode}")
            if image.mode not in ("L", "RGB", "RGBA"):
                has_alpha = "A" in image.mode or "transparency" in image.info
                image = image.convert("RGBA" if has_alpha else "RGB")
            return np.asarray(image, dtype=np.uint8).copy()
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError) as exc:
        raise InputError(name, f"not a readable PNG or JPEG image: {exc}") from None


def _npy(name: str, data: bytes) -> np.ndarray:
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(name, f"not a readable .npy array (no pickles): {exc}") from None
    if not isinstance(array, np.ndarray):
        raise InputError(name, "a .npy file holds one array")
    return array


def _kind(kind: Any) -> str:
    while isinstance(kind, OptionalOf):
        kind = kind.inner
    return str(getattr(kind, "kind", ""))


class RosBody:
    """A call whose body is one ROS 2 message (``application/x-ros2-cdr; type=T``): it fills
    the method's one input of the kind ``T`` maps to (or the one named by ``;input=NAME``);
    the other inputs, if any, come as a JSON object in the ``X-Brass-Inputs`` header."""

    def __init__(self, body: bytes, type_name: str, target: str | None, others: dict[str, Any]):
        self.body, self.type_name, self.target, self.others = body, type_name, target, others

    @classmethod
    def parse(cls, body: bytes, content_type: str, others: str | None) -> RosBody:
        given = _param(content_type, "type")
        if given is None:
            raise InputError("Content-Type", f"{ros.ROS_CDR} needs the message type: ;type=...")
        extra: Any = {}
        if others:
            try:
                extra = codecs.decode(others.encode(), codecs.JSON)
            except MalformedBody as exc:
                raise InputError("X-Brass-Inputs", str(exc)) from None
            if not isinstance(extra, dict):
                raise InputError("X-Brass-Inputs", "must be a JSON object of inputs by name")
        type_name = ros.message_type(given, "Content-Type")
        return cls(body, type_name, _param(content_type, "input"), extra)

    def inputs(self, method: MethodSpec) -> dict[str, Any]:
        wanted = ros.TYPES[self.type_name]
        if self.target is not None:
            name = self.target
        else:
            fits = [i.name for i in method.inputs if _kind(i.type) == wanted]
            if len(fits) != 1:
                found = ", ".join(fits) or "none"
                raise InputError(
                    "input",
                    f"a {self.type_name} fills an input of kind {wanted} ({found} here): "
                    "name it in the Content-Type, ;input=NAME",
                )
            name = fits[0]
        if name in self.others:
            raise InputError(name, "given both as the message and in X-Brass-Inputs")
        return {**self.others, name: ros.decode(self.body, self.type_name, name)}
