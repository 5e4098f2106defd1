"""Every size switch and tuning threshold of the package, each with its reason.

They are static structure: each is read at trace time and chooses between two programs that
compute the same thing (a dense or a banded path, a written-out or a library kernel), never
between two answers. The modules that apply them import them from here, so that coupled
switches move together.
"""

DENSE_MESH_MAX = 64
"""A mesh of at most this many coordinates (or a band matrix of at most this many rows) is
handled densely wherever a dense form exists: its point map (`ANCFMesh.precompute`), its
Newton block (`_integrator.newton`), modified Newton's correction operator and the band
factor (`banded.factor`). Below this size a dense matrix is ~10⁴ flops and a handful of
XLA:CPU thunks, where the band kernels' row loops cost a few thunks per row; above it the
dense forms grow as n², and the band kernels keep the cost linear. One constant, so that a
mesh never mixes the two forms."""

POINT_MAP_MAX = DENSE_MESH_MAX
"""`ANCFMesh.precompute`: the strains from one dense point map, a (points · n_u) × n matrix."""

DENSE_BLOCK_MAX = DENSE_MESH_MAX
"""`_integrator.newton`: a Newton block as the inverse of its dense Cholesky factor, solved by
two matrix products."""

OPERATOR_MAX = DENSE_MESH_MAX
"""Modified Newton forms its correction as one dense matrix (`with_operator`)."""

BAND_DENSE_MAX = DENSE_MESH_MAX
"""`banded.factor` / `solve_factored`: the explicit inverse and one matrix product. The mass
matrix is constant, so the inverse is computed once, and it loses nothing measurable
against back substitution (tests/test_banded.py)."""

BAND_UNROLL, BAND_UNROLL_ALL_MAX = 8, 24
"""The band substitutions' scans run `BAND_UNROLL` rows per trip, and all rows in one trip
for meshes of up to `BAND_UNROLL_ALL_MAX` scalar unknowns per direction: each trip of a loop
costs a few XLA:CPU thunks, while unrolling a larger mesh whole costs more compile time than
it saves."""

SMALL_UNROLL_MAX = 4
"""`small.solve` eliminates up to this many unknowns entry by entry and calls LAPACK above,
where the library call's fixed cost is repaid."""

ASCENDING_BY_MASK_MAX = 64
"""`dense.ascending` compares ranks elementwise (a (count, n) mask) up to this many entries
and sorts above, where that mask would be an n × n array on the sparse path."""

CPU_CHUNK_SIZE = 64
"""Members vmapped together on a CPU (`sweep(chunk_size=None)`): larger batches run as a
`lax.map` over chunks of this many, so that a chunk's state stays in cache through its time
loop; smaller chunks give up more of the batch's vectorization than they gain."""

STEP_BUCKETS_PER_OCTAVE = 4
"""A constant-step run's scan is `step_bucket(n)` steps long: n rounded up to one of this many
lengths per power of two, the steps past n run with h = 0 (a step that converges at once)
and are dropped. A new `dt` or `t1` then recompiles only when n leaves its bucket, for at most
2^(1/4) − 1 ≈ 19 % more (cheap) steps; exact lengths up to 16 steps."""
