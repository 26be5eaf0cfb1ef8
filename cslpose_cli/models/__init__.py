"""Where the parts come from, and what is known of them: ``importing`` (a user's CAD files ->
a BOP models folder), ``builtin`` (the built-in parts), ``random_parts`` (random parts with
T-LESS's mix of symmetries), ``symmetry`` (a mesh's symmetry, searched and checked; behind
``cslpose models info`` and ``cslpose symmetry``), ``lumps`` (random bodies of an exact symmetry
and random poses, the fixtures of the geometry's tests and benchmarks)."""
