"""Ships dbc/ and models/ inside the wheel as vehicle_ctrl/data/ (vehicle_ctrl/resources.py finds them there)."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SHIPPED = ("dbc", "models")


class BuildWithData(build_py):
    def run(self) -> None:
        super().run()
        data = Path(self.build_lib) / "vehicle_ctrl" / "data"
        shutil.rmtree(
            data, ignore_errors=True
        )  # a build folder left from an earlier build keeps no file we no longer ship
        for folder in SHIPPED:
            self.copy_tree(folder, str(data / folder))


setup(cmdclass={"build_py": BuildWithData})
