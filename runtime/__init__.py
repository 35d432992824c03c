"""QuadNet-MIMU edge runtime: Zenoh in, ONNX inference once per second, 3D position out. No torch."""

from quadnet.runtime.core.errors import QuadnetError

__all__ = ["QuadnetError", "version_line"]
DISTRIBUTION = "quadnet-mimu"


def version_line(tool: str, libraries: tuple[str, ...]) -> str:
    """``tool 0.1.0 (lib 1.2.3, ...)``: the installed versions, read from the package metadata (nothing is
    imported); a library that is not installed says so."""
    from importlib.metadata import PackageNotFoundError, version

    def of(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return f"{tool} {of(DISTRIBUTION)} ({', '.join(f'{lib} {of(lib)}' for lib in libraries)})"
