"""The portable node core compiles for microcontrollers: Cortex-M4F (hard float) and Cortex-M0
with Debian's ``gcc-arm-none-eabi``, ``-std=c99 -Wall -Wextra -Werror -pedantic``, and needs no
OS call and no heap: the only undefined symbols of the core are ``memset``/``memcpy``/``strcmp``
and the compiler's own helpers (plus ``sinf``/``cosf`` for the simulator).  Code sizes are
printed (``pytest -s``) and kept in the test report.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

C_DIR = Path(__file__).resolve().parents[2] / "clients" / "c"
GCC = shutil.which("arm-none-eabi-gcc")
TARGETS = {
    "cortex-m4f": ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"],
    "cortex-m0": ["-mcpu=cortex-m0", "-mthumb", "-mfloat-abi=soft"],
}
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Os", "-ffunction-sections", "-fdata-sections"]
ALLOWED = {"memset", "memcpy", "strcmp"}
OURS = re.compile(r"^bodycap_")  # calls between the core's own files
ALLOWED_SIM = ALLOWED | {"sinf", "cosf"}


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_node_core_compiles_for_the_mcu_without_os_or_heap(target, tmp_path, record_property):
    if GCC is None:
        pytest.skip("arm-none-eabi-gcc not found (Debian: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)")
    sizes = {}
    for name in ("bodycap_wire", "bodycap_node", "bodycap_sim"):
        obj = tmp_path / f"{name}.o"
        run = subprocess.run([GCC, *TARGETS[target], *FLAGS, "-c", str(C_DIR / f"{name}.c"), "-o", str(obj)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        size = subprocess.run([shutil.which("arm-none-eabi-size") or "size", str(obj)], capture_output=True,
                              text=True, timeout=30).stdout.splitlines()[1].split()
        sizes[name] = {"text": int(size[0]), "data": int(size[1]), "bss": int(size[2])}
        nm = subprocess.run([shutil.which("arm-none-eabi-nm") or "nm", "-u", str(obj)], capture_output=True,
                            text=True, timeout=30).stdout.split()
        undefined = {s for s in nm if s != "U" and not OURS.match(s)} - {s for s in nm if re.match(r"^__aeabi_|^__(add|sub|mul|div|"
                                                                                r"fix|float|extend|trunc)", s)}
        assert undefined <= (ALLOWED_SIM if name == "bodycap_sim" else ALLOWED), (name, undefined)
        assert sizes[name]["data"] == 0 and sizes[name]["bss"] == 0, f"{name} keeps no global state"
    record_property("code_size", sizes)
    print(f"\n{target} code size (bytes of .text): " + ", ".join(f"{k} {v['text']}" for k, v in sizes.items()))
    assert sizes["bodycap_node"]["text"] < 8192
