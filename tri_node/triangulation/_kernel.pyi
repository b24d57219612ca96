"""Type stub of the compiled module built from ``kernel/*.c`` (see ``_accel.py``)."""

from _typeshed import ReadableBuffer, WriteableBuffer

def polynomial(
    F: ReadableBuffer,
    e0: ReadableBuffer,
    e1: ReadableBuffer,
    P0: ReadableBuffer,
    P1: ReadableBuffer,
    x0: ReadableBuffer,
    x1: ReadableBuffer,
    X: WriteableBuffer,
    status: WriteableBuffer,
    threads: int = 1,
    /,
) -> None: ...
def lindstrom(
    F: ReadableBuffer,
    P0: ReadableBuffer,
    P1: ReadableBuffer,
    x0: ReadableBuffer,
    x1: ReadableBuffer,
    X: WriteableBuffer,
    status: WriteableBuffer,
    threads: int = 1,
    /,
) -> None: ...
def finish(
    P0: ReadableBuffer,
    P1: ReadableBuffer,
    facts: ReadableBuffer,
    x0: ReadableBuffer,
    x1: ReadableBuffer,
    X: WriteableBuffer,
    ok: ReadableBuffer,
    unit: WriteableBuffer,
    valid: WriteableBuffer,
    points: WriteableBuffer,
    error: WriteableBuffer,
    in_front: WriteableBuffer,
    threads: int = 1,
    /,
) -> None: ...
def normalising(
    u: ReadableBuffer, v: ReadableBuffer, sample: int, /
) -> tuple[float, float, float]: ...
def frames(
    u0: ReadableBuffer, v0: ReadableBuffer, u1: ReadableBuffer, v1: ReadableBuffer, sample: int, /
) -> tuple[tuple[float, float, float], tuple[float, float, float]]: ...
def image_frames(
    xs: ReadableBuffer,
    seen: ReadableBuffer,
    V: int,
    sample: int,
    frames: WriteableBuffer,
    /,
) -> None: ...
def records(
    F: ReadableBuffer,
    e0: ReadableBuffer,
    e1: ReadableBuffer,
    P0: ReadableBuffer,
    P1: ReadableBuffer,
    facts: ReadableBuffer,
    x0: ReadableBuffer,
    x1: ReadableBuffer,
    out: WriteableBuffer,
    error: WriteableBuffer,
    max_pixel: float,
    threads: int = 1,
    src: ReadableBuffer | None = None,
    plan: ReadableBuffer | None = None,
    sample: int = 0,
    median: WriteableBuffer | None = None,
    error32: WriteableBuffer | None = None,
    /,
) -> int: ...

class RecordsJob:
    def wait(self) -> int: ...

def records_start(
    F: ReadableBuffer,
    e0: ReadableBuffer,
    e1: ReadableBuffer,
    P0: ReadableBuffer,
    P1: ReadableBuffer,
    facts: ReadableBuffer,
    x0: ReadableBuffer,
    x1: ReadableBuffer,
    out: WriteableBuffer,
    error: WriteableBuffer,
    max_pixel: float,
    threads: int = 1,
    src: ReadableBuffer | None = None,
    plan: ReadableBuffer | None = None,
    sample: int = 0,
    median: WriteableBuffer | None = None,
    error32: WriteableBuffer | None = None,
    /,
) -> RecordsJob: ...
def sample_median(values: ReadableBuffer, max_sample: int, /) -> float: ...
def views(
    P: ReadableBuffer,
    C: ReadableBuffer,
    xs: ReadableBuffer,
    F: ReadableBuffer,
    E: ReadableBuffer,
    pair_ok: ReadableBuffer,
    optimal: int,
    max_pixel: float,
    X: WriteableBuffer,
    status: WriteableBuffer,
    threads: int = 1,
    dlt: ReadableBuffer | None = None,
    left: WriteableBuffer = ...,
    left_n: WriteableBuffer = ...,
    /,
) -> None: ...
def refine(
    P: ReadableBuffer,
    xs: ReadableBuffer,
    X0: ReadableBuffer,
    X: WriteableBuffer,
    converged: WriteableBuffer,
    cost: WriteableBuffer,
    threads: int = 1,
    /,
) -> None: ...
def views_finish(
    P: ReadableBuffer,
    facts: ReadableBuffer,
    xs: ReadableBuffer,
    X: ReadableBuffer,
    status: ReadableBuffer,
    unit: WriteableBuffer,
    valid: WriteableBuffer,
    points: WriteableBuffer,
    error: WriteableBuffer,
    in_front: WriteableBuffer,
    threads: int = 1,
    /,
) -> None: ...
