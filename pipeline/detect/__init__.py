"""Detection and sub-pixel localization of spheres: each frame's spheres found and fitted, and a whole movie's.

``method`` in :class:`DetectConfig` picks one of six methods (:func:`make_locator` builds it). Two fit the ideal
particle I(r) = [1 − tanh((r − D/2)/w)]/2, after the convolution-based least-squares method of the authors' lab
(M. D. Shattuck, Levich Institute):

* ``fast`` (the default, :mod:`~pipeline.detect.edge_fit`): every sphere fitted on its own edge annulus, neighbours
  held as they stand, three Gauss–Newton steps; spheres its candidates miss are searched for
  (:mod:`~pipeline.detect.hidden`). Where the first frame's spheres are not bright disks, the fast default becomes
  the profile method (:mod:`~pipeline.detect.look`).
* ``accurate`` (:mod:`~pipeline.detect.joint_fit`): every sphere refined against the model of the whole frame.

One fits the spheres' own image, for looks the ideal particle does not describe (a specular sphere's highlight):

* ``profile`` (:mod:`~pipeline.detect.profile_fit`): each sphere fitted inside its outline with the mean radial
  profile measured on the movie's first frame.

Two assume only that a sphere's image is radially symmetric (:mod:`~pipeline.detect.symmetry`):

* ``centroid``: the iterative intensity centroid (Crocker & Grier 1996);
* ``radial-symmetry``: the radial-symmetry centre (Parthasarathy 2012).

One finds small blurred spots, which have no outline to fit (:mod:`~pipeline.detect.spot`):

* ``spot``: band-passed centroids with a mass threshold between the plate's texture and the spots (Crocker & Grier
  1996), for colloids under a microscope. Where the first frame shows no layer of disks but shows such spots, the
  default becomes it (:mod:`~pipeline.detect.movie`).

Around them: the frame operations they share (:mod:`~pipeline.detect.frame_ops`), D for a movie whose D is not
known (:mod:`~pipeline.detect.diameter`), the light and the plate behind the spheres
(:mod:`~pipeline.detect.background`), and a whole movie's detection with every decision it makes
(:mod:`~pipeline.detect.movie`: :func:`detect_movie`).

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from pipeline.detect.background import FlatFielded, estimate_illumination, estimate_plate
from pipeline.detect.config import METHODS, DetectConfig
from pipeline.detect.diameter import estimate_diameter, estimate_outline_diameter, estimated_diameter
from pipeline.detect.locator import COLUMNS, Locator
from pipeline.detect.look import bright_share, method_for_look, unexplained_ratio
from pipeline.detect.methods import make_locator
from pipeline.detect.movie import DetectionPlan, Detections, Note, detect_movie, plan_detection

__all__ = [
    "COLUMNS",
    "METHODS",
    "DetectConfig",
    "DetectionPlan",
    "Detections",
    "FlatFielded",
    "Locator",
    "Note",
    "bright_share",
    "detect_movie",
    "estimate_diameter",
    "estimate_illumination",
    "estimate_outline_diameter",
    "estimate_plate",
    "estimated_diameter",
    "make_locator",
    "method_for_look",
    "plan_detection",
    "unexplained_ratio",
]
