"""The ORB-SLAM3 binding's system libraries: read from ldd, named as Debian packages, all present."""

from __future__ import annotations

import shutil

import pytest

from semslam.tracking.syslibs import binding_objects, debian_package, missing_libraries, parse_ldd

LDD = """\tlinux-vdso.so.1 (0x00007ffd)
\tlibORB_SLAM3-98c4e2f1.so => /site/orbslam3/../orbslam3_python.libs/libORB_SLAM3-98c4e2f1.so (0x7f)
\tlibSM.so.6 => not found
\tlibGL.so.1 => /lib/x86_64-linux-gnu/libGL.so.1 (0x7f)
\t/lib64/ld-linux-x86-64.so.2 (0x7f)
"""


def test_ldd_output_is_parsed_into_found_and_missing_libraries():
    libs = parse_ldd(LDD)
    assert libs == {"libORB_SLAM3-98c4e2f1.so": "/site/orbslam3/../orbslam3_python.libs/libORB_SLAM3-98c4e2f1.so",
                    "libSM.so.6": None, "libGL.so.1": "/lib/x86_64-linux-gnu/libGL.so.1"}


def test_sonames_map_to_debian_package_names():
    assert [debian_package(s) for s in ("libSM.so.6", "libICE.so.6", "libEGL.so.1", "libX11.so.6", "libGLX.so.0")] == \
        ["libsm6", "libice6", "libegl1", "libx11-6", "libglx0"]
    with pytest.raises(ValueError, match="libfoo.so"):
        debian_package("libfoo.so")


@pytest.mark.skipif(shutil.which("ldd") is None, reason="no ldd")
def test_the_binding_finds_every_library_it_links():
    # tools/install.sh installs what ldd reports missing; a machine (or image) without one of them
    # would fail only when the tracker starts (libSM.so.6: cannot open shared object file)
    objects = binding_objects()
    if not objects:
        pytest.skip("the orbslam3 binding is not installed")
    assert missing_libraries(objects) == [], "install them with: bash tools/install.sh"
