"""Builds the optional compiled step loop (``legibility.engines._kernel``); everything else is in pyproject.toml.

Without a C compiler the build skips the extension and ``legibility.engines``
uses its portable numpy path (same results, bit for bit, a few times slower).
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildExt(build_ext):
    def build_extensions(self) -> None:
        # Round every product and sum on its own, as numpy does (no fused multiply-add):
        # the compiled loop must agree bit for bit with the step-by-step learner.
        flags = ["/fp:precise"] if self.compiler.compiler_type == "msvc" else ["-O2", "-ffp-contract=off"]
        for extension in self.extensions:
            extension.extra_compile_args = [*extension.extra_compile_args, *flags]
        super().build_extensions()


setup(
    ext_modules=[Extension("legibility.engines._kernel", ["legibility/engines/_kernel.c"], optional=True)],
    cmdclass={"build_ext": BuildExt},
)
