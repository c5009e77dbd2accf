"""The code of a message class's codec, written from its ``WIRE`` table (as :mod:`dataclasses`
writes ``__init__``): straight-line ``_init``, ``encode_payload`` and ``decode_payload``, because
they run for every datagram. Used by :func:`ris_core.net.wire.messages._message` only."""

from __future__ import annotations

import dataclasses
import struct
from typing import Any

__all__ = ["compile_codec"]


def compile_codec(cls: type, _new, local_error: type[Exception], check_errors: tuple) -> None:
    """Write ``_init``, ``__init__``, ``encode_payload`` and ``decode_payload`` from ``cls.WIRE``."""
    ns: dict[str, Any] = {"_new": _new, "_cls": cls, "_Local": local_error, "_errors": check_errors}
    fmt, items, check, read, write, prepare = ">", [], [], [], [], []
    tail_expr = None
    for k, (names, codec) in enumerate(cls.WIRE):
        names = (names,) if isinstance(names, str) else tuple(names)
        n_items = len(codec.fmt)
        its = [f"i{len(items) + j}" for j in range(n_items)]
        items += its
        fmt += codec.fmt
        ns[f"_c{k}"], ns[f"_w{k}"], ns[f"_t{k}"] = codec.check, codec.from_wire, codec.to_wire
        ns[f"_n{k}"] = names[0]  # for messages: "Feedback: worse must be bool"
        for j, name in enumerate(names):
            ns[f"_s{k}_{j}"] = cls.__dict__[name].__set__
        value = names[0] if len(names) == 1 else f"({', '.join(names)},)"
        self_value = f"self.{names[0]}" if len(names) == 1 else f"({', '.join('self.' + n for n in names)},)"
        sets = (lambda obj, expr: [f"    _s{k}_0({obj}, {expr})"] if len(names) == 1 else
                [f"    _v = {expr}"] + [f"    _s{k}_{j}({obj}, _v[{j}])" for j in range(len(names))])
        check += sets("self", f"_c{k}(_n{k}, {value})")
        if codec.trusted:
            read += sets("obj", its[0])
            write.append(self_value)
        elif codec.plain:
            read += sets("obj", f"_w{k}(_n{k}, ({its[0]},), rest)")
            write.append(self_value)
        else:
            read += sets("obj", f"_w{k}(_n{k}, ({''.join(i + ', ' for i in its)}), rest)")
            # named items, so that pack is a plain call
            outs = [f"o{len(items) - n_items + j}" for j in range(n_items)] + (["tail"] if codec.tail else [])
            prepare.append(f"    {''.join(o + ', ' for o in outs)}= _t{k}({self_value})")
            write += outs[:n_items]
            if codec.tail:
                tail_expr = "tail"
    assert all(not c.tail for _, c in cls.WIRE[:-1]), "only the last field may have a tail"
    ns["_head"] = head = struct.Struct(fmt)
    unpacked = f"    {''.join(i + ', ' for i in items)}= _head.unpack{'_from' if tail_expr else ''}(payload)"
    size_check = (f"    if len(payload) < {head.size}:\n        raise ValueError(f'payload of {{len(payload)}} bytes "
                  f"is too short')\n    rest = payload[{head.size}:]" if tail_expr else
                  f"    if len(payload) != {head.size}:\n        raise ValueError(f'payload is {{len(payload)}} bytes,"
                  f" expected {head.size}')\n    rest = b''")
    args = ", ".join(cls.FIELDS)
    source = "\n".join([
        f"def _init(self, {args}):", "    try:", *("    " + line for line in check or ["    pass"]),
        "    except _errors as exc:", f"        raise _Local(f'{cls.__name__}: {{exc}}') from None",
        "def encode_payload(self):", *prepare,
        f"    return _head.pack({', '.join(write)}){' + tail' if tail_expr else ''}",
        "def decode_payload(payload):", size_check, *([unpacked] if items else []),
        "    obj = _new(_cls)", *read, "    return obj",
    ]).replace("(self, )", "(self)")
    exec(source, ns)  # noqa: S102 - our own table, as dataclasses does
    cls._init, cls.encode_payload = ns["_init"], ns["encode_payload"]
    cls.decode_payload = staticmethod(ns["decode_payload"])
    if "__init__" not in cls.__dict__:
        init = ns["_init"]
        cls.__init__ = type(init)(init.__code__, ns, "__init__", tuple(
            f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING) or None)
