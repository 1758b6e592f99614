"""Progress bars for a build: one bar per scene in flight, and one for the scenes done.

Workers (other processes) send ``(scene, stage, done, total)`` messages to the main process (see
``datagen.workers.pool``), which owns every bar, so the terminal output stays orderly.
"""

from __future__ import annotations

from tqdm import tqdm


class ProgressBoard:
    """Main-process view of the build's progress."""

    def __init__(self, n_scenes: int, enabled: bool = True):
        self.enabled = enabled
        self.overall = tqdm(total=n_scenes, desc="scenes", unit="scene", position=0, disable=not enabled)
        self.bars: dict[str, tqdm] = {}
        self.free_positions: list[int] = []

    def update(self, scene: str, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        bar = self.bars.get(scene)
        if bar is None:
            position = self.free_positions.pop(0) if self.free_positions else len(self.bars) + 1
            bar = self.bars[scene] = tqdm(total=total, position=position, leave=False, unit="pair")
        bar.set_description(f"{scene} {stage}", refresh=False)
        bar.total = total
        bar.n = done
        bar.refresh()

    def scene_done(self, scene: str) -> None:
        bar = self.bars.pop(scene, None)
        if bar is not None:
            self.free_positions.append(bar.pos if isinstance(bar.pos, int) else abs(bar.pos))
            bar.close()
        self.overall.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()
