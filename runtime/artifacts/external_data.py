"""ONNX external data found without the onnx package, from the protobuf wire format."""

from __future__ import annotations

# ---- external data, found without the onnx package -------------------------------------------------------------
# Where the ONNX schema (onnx/onnx.proto) holds a TensorProto: message -> {field number: message of that field}.
# A tensor elsewhere would be a field these messages do not define, which onnxruntime ignores.
_PROTO_CHILDREN = {
    "ModelProto": {7: "GraphProto", 20: "TrainingInfoProto", 25: "FunctionProto"},
    "GraphProto": {1: "NodeProto", 5: "TensorProto", 15: "SparseTensorProto"},
    "NodeProto": {5: "AttributeProto"},
    "AttributeProto": {5: "TensorProto", 6: "GraphProto", 10: "TensorProto", 11: "GraphProto",
                       22: "SparseTensorProto", 23: "SparseTensorProto"},
    "TrainingInfoProto": {1: "GraphProto", 3: "GraphProto"},
    "FunctionProto": {7: "NodeProto", 11: "AttributeProto"},
    "SparseTensorProto": {1: "TensorProto", 2: "TensorProto"},
    "TensorProto": {},
}
_TENSOR_NAME, _TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION, _LOCATION_EXTERNAL = 8, 13, 14, 1


def external_tensor(data: bytes) -> str | None:
    """The name of the first tensor of a serialised ONNX model that keeps its values outside it (an
    `external_data` entry, or `data_location` EXTERNAL), or None if there is none.

    It reads the protobuf wire format along every path on which the schema holds a tensor (initializers, sparse
    initializers, node attributes, subgraphs of If/Loop/Scan, functions, training graphs): onnx is not a runtime
    dependency, and the check must not rest on what one onnxruntime version happens to refuse (1.32 loads
    external data that lies beside the model, which the manifest's hash does not cover). Raises ValueError for
    bytes that are not protobuf."""
    view = memoryview(data)
    stack = [("ModelProto", 0, len(view))]
    while stack:  # depth first in file order; not recursive, as subgraphs may nest as deep as the file is long
        message, start, end = stack.pop()
        children = _PROTO_CHILDREN[message]
        name, external, inner = "", False, []
        for number, wire, value in _proto_fields(view, start, end):
            if number in children and wire == 2:
                inner.append((children[number], *value))
            elif message == "TensorProto":
                if number == _TENSOR_EXTERNAL_DATA or (number == _TENSOR_DATA_LOCATION and wire == 0
                                                       and value == _LOCATION_EXTERNAL):
                    external = True
                elif number == _TENSOR_NAME and wire == 2:
                    name = bytes(view[value[0]:value[1]]).decode("utf-8", "replace")
        if external:
            return ascii(name)[1:-1][:80] or "(unnamed)"
        stack.extend(reversed(inner))
    return None


def _proto_fields(view: memoryview, start: int, end: int):
    """(field number, wire type, value) of each field of the message in view[start:end]; the value of a
    varint is the integer, of a length-delimited field its (start, end), of a fixed-size one None."""
    pos = start
    while pos < end:
        key, pos = _varint(view, pos, end)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise ValueError(f"field number 0 at byte {pos}")
        if wire == 0:
            value, pos = _varint(view, pos, end)
        elif wire == 2:
            size, pos = _varint(view, pos, end)
            value = (pos, pos + size)
            pos += size
        elif wire in (1, 5):
            value = None
            pos += 8 if wire == 1 else 4
        else:  # 3 and 4 are the deprecated groups, which ONNX never writes; 6 and 7 do not exist
            raise ValueError(f"wire type {wire} at byte {pos}")
        if pos > end:
            raise ValueError(f"a field runs past the end of its message (byte {end})")
        yield number, wire, value


def _varint(view: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while pos < end and shift < 70:
        byte = view[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
    raise ValueError(f"a varint is truncated or longer than 10 bytes at byte {pos}")
