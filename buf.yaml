# `buf lint` (from the repository root): the wire and log contract under proto/, Buf's STANDARD rules, no
# exceptions. `buf breaking --against '.git#branch=main'`: WIRE, the binary encoding that Zenoh and the MCAP
# logs carry (the enum values' names changed once, to their STATE_ prefix, with their numbers kept).
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
breaking:
  use:
    - WIRE
