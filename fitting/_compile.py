"""The drivers' compiled programs, kept per (what, argument structure and shapes): a
second fit of the same kind of problem compiles nothing. Bounded: the least recently
used program goes once `MAX_PROGRAMS` are kept (a long session fitting many sizes
would otherwise hold every executable it ever built)."""

import collections

__all__ = ["CompileCache", "MAX_PROGRAMS"]

MAX_PROGRAMS = 64


class CompileCache:
    """A least-recently-used map from a key to a compiled program."""

    def __init__(self, size: int = MAX_PROGRAMS):
        self.size = size
        self._programs: collections.OrderedDict = collections.OrderedDict()

    def get(self, key, build):
        """The program for `key`, built by ``build()`` where it is not kept."""
        program = self._programs.get(key)
        if program is None:
            program = build()
            self._programs[key] = program
            if len(self._programs) > self.size:
                self._programs.popitem(last=False)
        else:
            self._programs.move_to_end(key)
        return program

    def __len__(self) -> int:
        return len(self._programs)
