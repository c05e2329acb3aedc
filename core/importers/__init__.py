"""Real driving logs in: Argoverse 2 (sensor logs, forecasting scenarios) and ScenarioNet pickles.

Each importer returns a ``Scene`` that passes ``core.scenario`` validation (world frame, box
centres, 10 Hz, start_frame 20) and raises ``ImporterError`` (one line ``<file>: <problem>``) on
bad input; the CLI writes the scene with ``core.scenario.save_scene``.
"""

from .av2 import import_av2
from .common import ImportConfig, ImporterError
from .scenarionet import export_scenarionet, import_scenarionet

__all__ = ["ImportConfig", "ImporterError", "export_scenarionet", "import_av2", "import_scenarionet"]
