"""server.eval.recording: the strategy that records each trial."""

from __future__ import annotations


def test_ig_then_sweeps_turns_to_sweeps_when_ig_is_done_or_keeps_missing() -> None:
    from types import SimpleNamespace

    from server.eval.recording import IGThenSweeps

    class Fake:
        def __init__(self, name: str, n: int) -> None:
            self.name, self.left, self.fallback = name, n, None

        def next_motion(self, ctx: object) -> str | None:
            if self.left == 0:
                return None
            self.left -= 1
            return self.name

        def finished(self, motion: object, reached: int, contact: bool) -> str:
            return self.name

    def run(ig_motions: int, contacts: list[bool]) -> list[str]:
        ig = Fake("ig", ig_motions)
        ig.fallback = Fake("sweep", 9)
        s = IGThenSweeps(ig, patience=2)
        out = []
        for c in contacts:
            m = s.next_motion(SimpleNamespace())
            out.append(m)
            s.finished(m, 0, c)
        return out

    assert run(1, [False, True, True]) == ["ig", "sweep", "sweep"]  # IG done after one motion
    assert run(9, [True, False, True, False, False, True]) == ["ig", "ig", "ig", "ig", "ig", "sweep"]
    assert run(9, [False, False, False]) == ["ig", "ig", "sweep"]  # two misses in a row
