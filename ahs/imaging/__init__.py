"""How a depth camera images a scene: intrinsics and projection (:mod:`.camera`), the
Mitsuba ray caster (:mod:`.render`, on the Dr.Jit variant of :mod:`.variant`), sensor
noise (:mod:`.noise`) and the sensor presets (:mod:`.presets`).

The lowest layer that knows about cameras: the sequence reader (:mod:`ahs.io`), the
simulators (:mod:`ahs.sensor`), the fitters and the reports build on it, and it builds
on nothing of the package but :mod:`ahs.errors` and :mod:`ahs.resources`.
"""
