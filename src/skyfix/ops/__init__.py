"""Flight-count surveys: operations judged from located paths, ADS-B matching, summaries.

See docs/ops.md. Entry points: :func:`skyfix.ops.survey.survey_flights`,
:func:`skyfix.ops.classify.classify_flight`, :func:`skyfix.ops.adsb_match.match_flight`.
"""

from skyfix.ops.adsb_match import MatchParams, match_flight, read_adsb_table
from skyfix.ops.classify import (
    OPERATIONS, ClassifyParams, RunwayGeometry, classify_flight, runway_designator,
)
from skyfix.ops.survey import SurveyRunway, runway_from_survey, survey_flights, summaries

__all__ = ["MatchParams", "match_flight", "read_adsb_table", "OPERATIONS", "ClassifyParams",
           "RunwayGeometry", "classify_flight", "runway_designator", "SurveyRunway",
           "runway_from_survey", "survey_flights", "summaries"]
