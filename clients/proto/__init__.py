"""The gRPC API's protobuf definition (``reachcast.proto``) and its generated code (``scripts/gen_proto.sh``).

It lives with the clients so that they need nothing of the service; the server imports it from here too, so
there is one definition and one generated copy.
"""
