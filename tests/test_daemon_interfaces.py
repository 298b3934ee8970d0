"""The daemon's collaborators: the real analyzer and every test double implement the typed protocols."""

from appliance.analysis import Analyzer
from appliance.daemon import interfaces
from tests.helpers.pipeline import INTR, FailingEstimator, MotionAnalyzer, settings_for


def test_the_real_analyzer_and_the_stand_in_are_analyzers(tmp_path):
    s = settings_for(tmp_path)
    assert isinstance(Analyzer(s, INTR), interfaces.Analyzer)
    assert isinstance(MotionAnalyzer(s, INTR), interfaces.Analyzer)


def test_the_failing_estimator_is_an_estimator():
    assert isinstance(FailingEstimator(), interfaces.Estimator)


def test_a_double_missing_a_method_is_not_an_analyzer():
    # A misspelt method must not let a double through (the daemon would call the real name and fail).
    class Misspelt:
        intrinsics = INTR

        def process(self, t, depth, motion=None):
            return []

        def comand(self, cmd, now):
            return []
    assert not isinstance(Misspelt(), interfaces.Analyzer)
    assert not isinstance(object(), interfaces.Estimator)
