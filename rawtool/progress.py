"""Progress bars for long work: tqdm on stderr, shown only on a terminal (not in logs or pipes)."""

from tqdm import tqdm


def progress(iterable, desc: str, unit: str, enabled: bool = True):
    """`iterable` wrapped in a tqdm bar when `enabled` and stderr is a terminal."""
    return tqdm(iterable, desc=desc, unit=unit, disable=None if enabled else True, leave=False)
