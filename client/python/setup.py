"""Build hook: generates the a4a.v1 stubs from the repository's proto/ into the package.

The stubs are never edited by hand or committed; every build (``pip install ./client/python``)
regenerates them from ``proto/a4a/v1/policy.proto`` with grpcio-tools, so the Python client can
never drift from the server's API. ``A4A_PROTO_DIR`` points elsewhere when the package is built
outside the repository.
"""

import os
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PROTO_FILE = "a4a/v1/policy.proto"


def proto_root() -> Path:
    root = Path(os.environ.get("A4A_PROTO_DIR", HERE.parent.parent / "proto"))
    if not (root / PROTO_FILE).is_file():
        raise SystemExit(f"a4a-client build: {root / PROTO_FILE} not found; set A4A_PROTO_DIR to the repository's proto/ directory")
    return root


def generate(out: Path) -> None:
    from grpc_tools import protoc  # a build requirement (pyproject.toml)

    include = Path(protoc.__file__).resolve().parent / "_proto"
    out.mkdir(parents=True, exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{proto_root()}",
        f"-I{include}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        PROTO_FILE,
    ]
    if protoc.main(args) != 0:
        raise SystemExit("a4a-client build: protoc failed on " + PROTO_FILE)
    # The generated modules import each other as `a4a.v1.*`, which is this package.
    (out / "a4a" / "v1" / "__init__.py").write_text('"""Generated a4a.v1 protobuf and gRPC stubs."""\n')


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        generate(Path(self.build_lib))


setup(cmdclass={"build_py": BuildWithStubs})
