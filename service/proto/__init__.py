"""Protobuf definition of the gRPC API and its generated code (scripts/gen_proto.sh)."""
