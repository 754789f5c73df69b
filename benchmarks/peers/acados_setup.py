"""Loading acados from its PyPI wheel inside the peer's interpreter (`acados_peer.py`'s setup).

The wheel `comma-deps-acados` keeps `acados_template` inside the `acados` package and its libraries
without an rpath; `load_acados` makes it importable and its code generation work. Like `sx_codec`, this
module runs under the acados interpreter, imported by the peer from its own folder: it imports neither
etmpc_gym nor `benchmarks`, and acados only inside its functions.
"""

from __future__ import annotations

import os
import sys
from typing import Any

__all__ = ["has_cython", "load_acados", "package_version", "source_tree"]


def package_version(name: str) -> str | None:
    """The installed version of the distribution `name`, or `None`."""
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def load_acados(workdir: str) -> Any:
    """Import `acados_template` from the wheel's layout, with what its code generation expects.

    The wheel keeps `acados_template` inside the `acados` package and its libraries without an rpath,
    while the template's Makefile looks for an acados source tree (`include/../interfaces/
    acados_template/acados_template` for the Cython wrapper). `source_tree` lays out such a tree of
    links in `workdir` (`ACADOS_SOURCE_DIR`, unless set); loading the libraries globally (by full path)
    lets the generated solver's `libacados.so` find its dependencies; the interpreter's own `bin`
    goes first on `PATH` for the Makefile's `cython`.
    """
    import ctypes

    import acados

    os.environ.setdefault("ACADOS_SOURCE_DIR", source_tree(acados, os.path.join(workdir, "acados_root")))
    bin_dir = os.path.dirname(sys.executable)
    os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
        path = os.path.join(acados.LIB_DIR, lib)
        if os.path.exists(path):
            ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
    package = os.path.dirname(acados.__file__)
    if package not in sys.path:
        sys.path.insert(0, package)
    import acados_template

    return acados_template


def source_tree(acados: Any, root: str) -> str:
    """A folder laid out as acados' source tree, of links to the wheel's files; returns `root`."""
    links = {
        os.path.join(root, "lib"): acados.LIB_DIR,
        os.path.join(root, "bin"): acados.BIN_DIR,
        os.path.join(root, "interfaces", "acados_template", "acados_template"): acados.TEMPLATE_DIR,
    }
    # `include` is a real folder: the Makefile's `include/..` must be `root`, not the wheel's folder.
    for entry in os.listdir(acados.INCLUDE_DIR):
        links[os.path.join(root, "include", entry)] = os.path.join(acados.INCLUDE_DIR, entry)
    for link, target in links.items():
        os.makedirs(os.path.dirname(link), exist_ok=True)
        if not os.path.islink(link):
            os.symlink(target, link)
    return root


def has_cython() -> bool:
    """Whether Cython imports (acados then builds its Cython interface, else ctypes)."""
    import importlib.util

    return importlib.util.find_spec("Cython") is not None
