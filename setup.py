"""The optional C extension of matching (``dran_lightning/localization/rowpass.c``).

Everything else is in pyproject.toml. ``optional=True``: where no C compiler works the install
goes on without it and matching runs its torch passes (``localization/native.py``).
"""

import sys

from setuptools import Extension, setup

FLAGS = (
    [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off", "-fno-math-errno", "-pthread"]
)

setup(
    ext_modules=[
        Extension(
            "dran_lightning.localization._rowpass",
            sources=["dran_lightning/localization/rowpass.c"],
            extra_compile_args=FLAGS,
            extra_link_args=[] if sys.platform == "win32" else ["-pthread"],
            optional=True,
        )
    ]
)
