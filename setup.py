"""The compiled kernel of agent.safety's backup barrier; everything else is in pyproject.toml.

``optional``: where no C compiler is found the install still succeeds and agent.safety
uses its numpy reference (same numbers, slower)."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "agent._barrier",
            ["agent/_barrier.c"],
            # No fused multiply-adds: the kernel rounds exactly as the numpy reference.
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
            optional=True,
        )
    ]
)
