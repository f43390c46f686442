"""Progress bars for long stages (tqdm on stderr; silent when disabled or not a terminal)."""

from __future__ import annotations

from tqdm.auto import tqdm


class Progress:
    """Callable ``progress(stage, k, n)`` that keeps one bar per stage."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._bars: dict[str, tqdm] = {}

    def __call__(self, stage: str, k: int, n: int) -> None:
        if not self.enabled:
            return
        bar = self._bars.get(stage)
        if bar is None:
            bar = self._bars[stage] = tqdm(total=n, desc=stage, unit="step", leave=True)
        bar.n = k
        bar.refresh()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
