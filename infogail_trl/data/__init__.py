"""Demonstrations in MCAP: record, store, load (format: ``docs/demo_format.md``).

Example:
    >>> import tempfile
    >>> from infogail_trl.data import ensure_circles_demos, load_demos
    >>> path = ensure_circles_demos(tempfile.mkdtemp() + "/circles.mcap", episodes_per_mode=2,
    ...                             horizon=16, speed=0.02, seed=0)
    >>> demos = load_demos(path)
    >>> demos.batch_size, demos["observation"].shape
    (torch.Size([96]), torch.Size([96, 10]))
"""

from infogail_trl.data.buffer import demo_replay_buffer
from infogail_trl.data.digest import demo_content_sha256
from infogail_trl.data.errors import (
    DemoCorruptError,
    DemoFormatError,
    DemoIntegrityWarning,
    DemoSchemaError,
    DemoTruncatedError,
    DemoTruncatedWarning,
    DemoVersionError,
    NotADemoFileError,
)
from infogail_trl.data.file_reader import KeySpec
from infogail_trl.data.format import FORMAT_VERSION
from infogail_trl.data.info import DemoInfo, demo_info, read_demo_metadata
from infogail_trl.data.reader import (
    count_demo_steps,
    iter_episodes,
    load_demos,
    resolve_demo_paths,
)
from infogail_trl.data.recorders import (
    Recorder,
    RecorderOption,
    available_recorders,
    ensure_circles_demos,
    get_recorder,
    record_demos,
    register_recorder,
)
from infogail_trl.data.writer import DemoWriter

__all__ = [
    "FORMAT_VERSION",
    "DemoCorruptError",
    "DemoFormatError",
    "DemoInfo",
    "DemoIntegrityWarning",
    "DemoSchemaError",
    "DemoTruncatedError",
    "DemoTruncatedWarning",
    "DemoVersionError",
    "DemoWriter",
    "KeySpec",
    "NotADemoFileError",
    "Recorder",
    "RecorderOption",
    "available_recorders",
    "count_demo_steps",
    "demo_content_sha256",
    "demo_info",
    "demo_replay_buffer",
    "ensure_circles_demos",
    "get_recorder",
    "iter_episodes",
    "load_demos",
    "read_demo_metadata",
    "record_demos",
    "register_recorder",
    "resolve_demo_paths",
]
