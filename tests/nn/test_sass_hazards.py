"""tools/gpu/sass_hazards.py, the check that ruled out a ptxas register hazard in the fused
kernel's warp-group products (docs/benchmarks.md, "Fused inference kernel"): it must flag each
kind of violation and nothing in a correct schedule. The listings follow nvdisasm's format."""

from __future__ import annotations

import importlib.util
from pathlib import Path

TOOL = Path(__file__).resolve().parents[2] / "tools" / "gpu" / "sass_hazards.py"
spec = importlib.util.spec_from_file_location("sass_hazards", TOOL)
sass = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sass)


def listing(*instrs: str) -> str:
    return "\n".join(f"        /*{16 * (i + 1):04x}*/                   {s} ;" for i, s in enumerate(instrs))


def test_each_violation_is_named_with_its_address():
    text = listing("WARPGROUP.ARRIVE",
                   "HGMMA.64x64x16.F32 R24, R120, gdesc[UR12].tnspB, R24",   # acc R24..R55, A R120..R123
                   "FMNMX R121, RZ, R89, !PT",                                 # writes an A register
                   "FADD R3, R30, R2",                                         # reads an accumulator
                   "IMAD.WIDE.U32 R54, R1, 0x2, R16",                          # R54..R55: accumulator
                   "WARPGROUP.DEPBAR.LE gsb0, 0x0",
                   "FADD R3, R30, R2")                                         # after the wait: fine
    found = sass.check(text)
    assert [f.split(":")[0] for f in found] == ["0030", "0040", "0050"]
    assert "A register" in found[0] and "reads R30" in found[1] and "writes R54" in found[2]
    chained = listing("HGMMA.64x32x16.F32 R24, R120, gdesc[UR12].tnspB, R24",  # acc R24..R39
                      "HGMMA.64x32x16.F32 R56, R36, gdesc[UR16].tnspB, R56")   # A R36..R39: in flight
    assert sass.check(chained) == ["0020: HGMMA reads as A the accumulator of the HGMMA at 0010"]


def test_a_correct_chain_passes():
    text = listing("WARPGROUP.ARRIVE",
                   "HGMMA.64x32x16.F32 R24, R52, gdesc[UR16].tnspB, R24",      # acc R24..R39
                   "FMNMX R88, RZ, R90, !PT",                                  # unrelated registers
                   "HGMMA.64x32x16.F32 R24, R48, gdesc[UR20].tnspB, R24, gsb0",  # chained accumulator
                   "IMAD.WIDE.U32 R16, R106, 0x2, R16",
                   "WARPGROUP.DEPBAR.LE gsb0, 0x0",
                   "F2FP.F16.F32.PACK_AB R52, R25, R24")                       # now free to use
    assert sass.check(text) == []


def test_register_widths_and_control_flow():
    assert sass.width("LDS.128") == 4 and sass.width("LDG.E.64") == 2 and sass.width("CS2R") == 2
    assert sass.width("HMMA.16816.F32") == 4 and sass.width("LDSM.16.MT88.4") == 4
    assert sass.width("LDSM.16.M88.2") == 2 and sass.width("FADD") == 1
    text = listing("HGMMA.64x64x16.F32 R24, gdesc[UR4].tnspA, gdesc[UR12].tnspB, R24",  # A from shared
                   "MOV R120, R2",                                             # no register A: fine
                   "BRA 0x100",
                   "WARPGROUP.DEPBAR.LE gsb0, 0x0")
    found = sass.check(text)
    assert len(found) == 1 and "control flow" in found[0]
