"""Our WOMD schema (``womd_scenario.proto``), loaded without generated Python code.

``womd_scenario.desc`` is the compiled ``FileDescriptorSet`` of the .proto (regenerate with
``python -m grpc_tools.protoc -I hpp/data/proto --descriptor_set_out=hpp/data/proto/womd_scenario.desc
hpp/data/proto/womd_scenario.proto``; a test checks it is current). Loading the descriptor into a
private pool works with every protobuf runtime from 4.x on, unlike generated ``_pb2`` modules,
which pin the runtime version they were generated with.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PROTO_PACKAGE = "hpp.womd"


@lru_cache(maxsize=None)
def _pool() -> descriptor_pool.DescriptorPool:
    data = resources.files(__package__).joinpath("womd_scenario.desc").read_bytes()
    files = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for file_proto in files.file:
        pool.Add(file_proto)
    return pool


@lru_cache(maxsize=None)
def message_class(name: str):
    """The message class ``hpp.womd.<name>`` (e.g. ``"Scenario"``)."""
    return message_factory.GetMessageClass(_pool().FindMessageTypeByName(f"{PROTO_PACKAGE}.{name}"))
