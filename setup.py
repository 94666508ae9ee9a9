"""Build script for the optional C extension only; all package metadata lives in pyproject.toml.

``flexarm_env._fastenv`` speeds up the single-env step (see flexarm_env/fastpath.py). It is
optional: if it cannot be built (no compiler, no numpy headers), setuptools warns and installs the
package without it, and the env steps in pure Python.
"""

from setuptools import Extension, setup

try:
    import numpy
except ImportError:  # only without build isolation (pyproject.toml's build requirements include numpy)
    numpy = None

ext_modules = []
if numpy is not None:
    ext_modules.append(
        Extension(
            "flexarm_env._fastenv",
            ["flexarm_env/_fastenv.c"],
            include_dirs=[numpy.get_include()],
            extra_compile_args=["-O2"],
            optional=True,
        )
    )

setup(ext_modules=ext_modules)
