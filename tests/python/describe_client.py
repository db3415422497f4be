"""A user's Python client of the learner's live policy, made from proto/ alone.

Generates the gRPC stubs from the .proto files with grpcio-tools, lists the services over
reflection with grpcio-reflection (which asks the v1alpha protocol), asks Describe what to send,
builds an observation for the first light of the first scenario from the feature names alone
(queues on its movements, the flags of its phases and of the movements each serves) and asks
Act. Prints one JSON line with what it learned; tests/tests/python_client.rs checks it.

    python describe_client.py HOST:PORT PROTO_ROOT OUT_DIR   (LEARNER_TOKEN: the bearer token)
"""

import json
import os
import sys

import grpc
from grpc_tools import protoc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)


def main():
    address, proto_root, out = sys.argv[1:4]
    os.makedirs(out, exist_ok=True)
    status = protoc.main(
        ["protoc", "-I", proto_root, f"--python_out={out}", f"--grpc_python_out={out}",
         "traffic/v1/service.proto"]
    )
    if status != 0:
        sys.exit(f"protoc failed on {proto_root}/traffic/v1/service.proto")
    sys.path.insert(0, out)
    from traffic.v1 import service_pb2, service_pb2_grpc

    channel = grpc.insecure_channel(address)
    services = sorted(ProtoReflectionDescriptorDatabase(channel).get_services())
    metadata = [("authorization", "Bearer " + os.environ.get("LEARNER_TOKEN", ""))]
    live = service_pb2_grpc.LivePolicyStub(channel)
    description = live.Describe(service_pb2.DescribeRequest(), metadata=metadata)

    names = list(description.feature_names)
    index = {name: i for i, name in enumerate(names)}
    light = description.scenarios[0].lights[0]
    observation = [0.0] * description.obs_dim
    for m, _ in enumerate(light.movements):
        observation[index[f"m{m}.valid"]] = 1.0
        observation[index[f"m{m}.queue"]] = 0.1 * (m + 1)
    for phase in light.phases:
        observation[index[f"p{phase.action}.valid"]] = 1.0
        for m in phase.serves:
            observation[index[f"p{phase.action}.serves.m{m}"]] = 1.0
    reply = live.Act(service_pb2.ActRequest(observations=observation), metadata=metadata)
    probabilities = list(reply.probabilities)
    print(json.dumps({
        "services": services,
        "architecture": description.architecture,
        "obs_dim": description.obs_dim,
        "action_count": description.action_count,
        "feature_count": len(names),
        "scenario": description.scenarios[0].name,
        "light": light.id,
        "movements": len(light.movements),
        "phases": [{"action": p.action, "net_phase_index": p.net_phase_index, "serves": list(p.serves)}
                   for p in light.phases],
        "action": reply.phases[0],
        "probabilities": probabilities,
        "policy_version": reply.policy_version,
    }))


if __name__ == "__main__":
    main()
