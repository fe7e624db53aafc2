"""The wheel carries what the defaults need: the shipped scenarios (``diagrams/*.yaml``) and the
lab's files (``flight/arena.yaml``, ``flight/crazyflies.yaml``, the Foxglove layout), copied into
``drake_mfc/data/`` at build time. The top-level folders stay the source; from a checkout
(editable install) the package reads them there (``drake_mfc.common.shipped``)."""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
#: (the source folder, the files of it the wheel carries)
SHIPPED = (("diagrams", ("*.yaml",)), ("flight", ("arena.yaml", "crazyflies.yaml", "foxglove_layout.json")))


class BuildWithShippedFiles(build_py):
    def run(self):
        super().run()
        if self.editable_mode:         # an editable install reads the checkout's own folders
            return
        for folder, patterns in SHIPPED:
            dest = Path(self.build_lib) / "drake_mfc" / "data" / folder
            dest.mkdir(parents=True, exist_ok=True)
            for pattern in patterns:
                for f in sorted((ROOT / folder).glob(pattern)):
                    shutil.copy2(f, dest / f.name)


setup(cmdclass={"build_py": BuildWithShippedFiles})
