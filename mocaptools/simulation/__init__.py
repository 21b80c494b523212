"""A simulated tracking motion-capture studio, with ground truth.

Modules
-------
- :mod:`~mocaptools.simulation.studio`: the studio a seed makes: true and
  nominal rigs, control points, glints, each camera's hardware truth, the
  :class:`Realism` switches, :func:`lens_departure_px`;
- :mod:`~mocaptools.simulation.subject`: the walking subjects' markers
  (:class:`Walk`, :data:`MARKER_NAMES`; a group of up to three walking
  together, :class:`GroupWalk`, :func:`subject_walks`, :func:`marker_names`)
  and the positions of still points;
- :mod:`~mocaptools.simulation.stage`: the stages' controllers (:func:`aim`,
  the calibration's grid and sweeps), the servo and the encoders;
- :mod:`~mocaptools.simulation.frames`: what each frame shows and how it is
  drawn (with :mod:`mocaptools.imaging`, or as the ideal Gaussian blobs of
  :func:`render_blobs`);
- :mod:`~mocaptools.simulation.sessions`: :func:`simulate_calibration`,
  :func:`simulate_capture` and :func:`shifted_copy`, writing the recordings
  and their ground truth;
- :mod:`~mocaptools.simulation.wand`: :func:`simulate_wand`, the wand session
  (the wand, its wave, the ground frame, the stages' tracking with offsets).

The studio follows the paper's prototype: six pan-tilt stages hung from a 3 m
ceiling around a 10 m x 8 m room, each carrying a 512 x 528 mono8 camera (up to
262 frames/s) with a pan range of 180 deg and a tilt range of 90 deg. At home
(both joints 0) every camera looks at the middle of the room. A larger studio
has up to twelve: cameras 7 to 12 hang lower (2.4 m) on the walls between the
first six (:func:`stage_mounts`); their build tolerances come from streams of
their own, so the first six are those of the 6-camera studio.

The true rig differs from the nominal (designed) one by build tolerances: each
axis tilted by up to 1 deg and moved by about a centimetre, the home orientation
off by up to 3 deg and the home position by up to 3 cm, the focal length by up
to 3 %, the principal point by a few pixels, and a real barrel lens. The studio
depends on the seed (and the realism switches) alone, so the calibration and
capture sessions simulated with one seed come from the same studio.

Real hardware
-------------
By default the studio also has the departures of real hardware from the ideal
model, each one switched by a field of :class:`Realism` (``Realism.ideal()``:
all off, the ideal studio of Gaussian blobs, a 5-term lens, perfect encoders
and nothing bright but the markers):

- ``blobs``: markers are retroreflective spheres (body markers 14 mm, control
  points 19 mm across) imaged as flat-top disks of radius
  ``0.5 * diameter * fx / depth`` pixels, whose surface brightness falls as
  ``1 / depth**2`` (markers nearer than about 5 m saturate at 255), blurred by
  each camera's optics (a Gaussian PSF of 0.45-0.65 px), integrated over the
  pixels, with a faint halo (2 % of the light) and shot noise
  (:mod:`mocaptools.imaging`). Off: pixel-integrated Gaussian blobs
  (:func:`render_blobs`) with Gaussian read noise, as sized for 19 and 25 mm.
- ``blur``: motion blur over each camera's exposure (1-2 ms, centred on the
  frame's stamp) from the marker's motion and the camera's rotation: the image
  is the mean of the marker's images at up to 16 instants of the exposure, one
  per quarter pixel of its path, each projected with the true angles at that
  instant. Off: every point imaged at the stamp.
- ``lens``: a 12-term OpenCV lens (rational ``k4, k5, k6`` and thin prism
  ``s1 .. s4`` beyond ``k1, k2, p1, p2, k3``) whose projection departs from the
  best 5-term fit (:func:`lens_departure_px`) by 0.1-0.3 px at the image's
  corners. Off: a 5-term lens.
- ``encoders``: the stage encoders' errors. The joint states' stamps are late
  by 0.5-3 ms (``joint_time_offset_ns``, the same for both joints of a camera);
  the readings ``r`` relate to the true angles by a gain error of 0.1-0.3 %
  (``joint_scale``) and a once-a-revolution eccentricity of 0.002-0.01 deg
  (``joint_harmonics``, k = 1): ``angle = scale * r + c1 cos r + s1 sin r``;
  and by backlash of 0.002-0.006 deg (the reading lags the angle by half of it
  in the direction of the last motion). Off: the readings are the angles at the
  stamps, with noise.
- ``background``: things bright besides the markers: 6-12 glints fixed in the
  world (lamps on the walls, shiny fittings near the ceiling and on light
  stands, several seen by three or more cameras at once, so they move in the
  images as the cameras turn), 20-60 hot pixels (+30..+200 DN) and 1-5 stuck
  pixels (255) per camera at fixed positions, and a slowly varying background
  level (vignetting and a lamp's glow, 5-40 DN). Off: a flat 12 DN.

All of them but the glints and defects are invisible in the recording itself;
every true value is written beside it (below). The controllers aim with the
nominal rig: commands are what a controller wants, the servo follows them, the
encoders measure the result.

Sessions
--------
- calibration: surveyed control points on the floor and on stands; every stage
  runs a serpentine grid over its whole range and holds at each pose, or with
  ``sweep=True`` sweeps its range continuously (passes between random angles,
  each at its own constant speed of 0.1-0.6 rad/s, reversing every few seconds,
  so the cameras turn during exposures at several speeds both ways: what a
  calibration needs to see the encoders' time offset).
- wand: a person waves a three-marker wand (0, 0.12 and 0.50 m along a bar)
  all over the volume (heights 0.1-2.2 m) in every direction; the stages track
  the wand's centre through the capture's controller, each aiming off it by a
  slowly varying angle of up to 12 deg so that the wand crosses the whole
  image; an L-shaped ground frame of four markers (``wand.json``) lies on the
  floor for the first 3 s, then is taken away.
- capture: a subject wearing 33 markers walks and turns over the whole studio;
  the stages track the subject through a controller (commands at 500 Hz) and a
  servo with lag, rate and acceleration limits; the measured angles (1 kHz)
  carry encoder noise. ``fixed=True`` holds every stage at home. With
  ``n_subjects`` of 2 or 3, a group walks together (each subject at its own
  place around the group's centre, at least 1.3 m from the others, with its
  own stride and heading) and the stages track the subjects' centroid (the mean
  of their pelvises); the markers of subject i are named ``S{i}_HEAD_TOP`` and
  so on.

Images: markers on the far side of the body are not seen, markers at the image
edge are cut, and spurious reflections appear now and then. Frames of one
instant carry stamps that differ by tens of microseconds between cameras.

Ground truth
------------
Beside each recording:

- ``true_rig.json`` (and ``nominal_rig.json``): the studio's true rig with every
  value a rig file can hold (the full lens, ``joint_scale``,
  ``joint_time_offset_ns``, ``joint_harmonics``; and ``static_reflections``,
  the glints at their true places with the default radius, which
  ``nominal_rig.json`` has not);
- ``truth.json``: the rest: ``format``
  (``"mocaptools-simulation-truth"``), ``version``, ``kind``, ``seed``,
  ``realism`` (the five switches), ``sweep``, ``marker_diameter_m`` (the
  session's markers: body markers or control points), ``marker_reflectivity``
  (per marker, a factor of the surface brightness), ``brightness``
  (``surface_dn_at_1m``: a marker's surface brightness is this times its
  reflectivity over depth squared; ``halo_fraction``, ``halo_sigma_px``),
  ``glints_world`` ([x, y, z] per glint, metres), ``glint_diameter_m``,
  ``glint_surface_dn``, ``joint_noise_rad``, and ``cameras``: per camera id
  ``exposure_s`` (0 without motion blur), ``psf_sigma_px``, ``gain_dn_per_e``,
  ``read_noise_dn``, ``backlash_rad`` ([pan, tilt]), ``lens_departure_px`` (the
  true lens against its best 5-term fit at the four corners),
  ``pixel_defects`` (``rows``, ``cols``, ``values``, ``stuck``), ``background``
  (:class:`mocaptools.imaging.BackgroundParams` fields, or ``{"level_dn": 12}``
  when flat; a frame stamped ``t_ns`` has the level
  ``imaging.background_field((h, w), (t_ns - EPOCH_NS) / 1e9, background)``,
  ``EPOCH_NS`` the sessions' first instant) and, in sweeps, ``sweep_knots``
  (``{"pan": [[s, rad], ...], "tilt": ...}``: the commands, linear between
  these knots, seconds since ``EPOCH_NS``). Glints are disks of ``glint_diameter_m`` at the
  surface brightness ``glint_surface_dn`` (DN, whatever their distance). A
  capture of several subjects adds ``n_subjects`` (``marker_reflectivity``
  then holds their markers in the order of ``truth_markers.csv``'s names);
- ``truth_angles.csv``: the true stage angles at every frame's stamp
  (mid-exposure): ``step, camera, stamp_ns, pan_rad, tilt_rad, pan_rate_rad_s,
  tilt_rate_rad_s``;
- captures: ``truth_markers.csv``, every marker's true position per time step
  and how many cameras see it; calibrations: ``control_points.csv``; wand
  sessions: ``truth_markers.csv`` (the wand's markers at every step, the ground
  frame's while it lies there, at full precision), ``wand.json`` and, in
  ``truth.json``, ``wand`` (the geometry and when the ground frame was taken away).
"""

from .frames import (BLUR_STEP_PX, HALO_FRACTION, HALO_SIGMA_PX, MAX_BLUR_SAMPLES, NOTHING_SHOWN, SPURIOUS_PER_FRAME,
                     SURFACE_DN_AT_1M, BackgroundLevel, FrameRenderer, FrameViews, Reflectors, ShownPoints,
                     render_blobs, render_frame, visible)
from .sessions import (BODY_MARKER_DIAMETER_M, CAMERA_SKEW_NS, CONTROL_MARKER_DIAMETER_M, IDEAL_BODY_BLOB_DIAMETER_M,
                       IDEAL_CONTROL_BLOB_DIAMETER_M, REFLECTIVITY_RANGE, SessionFiles, Timeline, shifted_copy,
                       simulate_calibration, simulate_capture)
from .stage import (COMMAND_RATE_HZ, JOINT_NOISE_RAD, JOINT_RATE_HZ, MOVE_ACCELERATION, MOVE_SPEED, SWEEP_PAN_RAD_S,
                    SWEEP_TILT_RAD_S, CommandFn, GridCommands, PanTiltAngles, Servo, StageMotion, SweepCommands, aim,
                    backlash_play, calibration_grid, encoder_readings, run_servo, stage_motion)
from .studio import (BACKGROUND_DN, BACKLASH_RANGE_RAD, CEILING_M, DEG, ECCENTRICITY_RANGE_RAD, EPOCH_NS,
                     EXPOSURE_RANGE_S, GAIN_DN_PER_E, GLINTS_RANGE, HOT_PIXELS_RANGE, HOT_PIXEL_DN, IMAGE_HEIGHT,
                     IMAGE_WIDTH, JOINT_GAIN_ERROR_RANGE, JOINT_OFFSET_RANGE_NS, MAX_CAMERAS, MAX_FPS,
                     NOMINAL_FOCAL_PX, PAN_RANGE_RAD, PRISM_R4, PRISM_RANGE, PSF_SIGMA_PX, PSF_SIGMA_RANGE_PX,
                     RATIONAL_RANGE, READ_NOISE_DN, ROOM_HALF_M, STUCK_PIXELS_RANGE, TILT_RANGE_RAD, WALL_MOUNT_M,
                     CameraHardware, Glints, LensDeparture, Realism, Studio, lens_departure_px, make_studio,
                     stage_mounts)
from .subject import (GROUP_RADIUS_M, GROUP_SPIN_PERIOD_S, MARKER_NAMES, MAX_SUBJECTS, WALK_HALF_M, GroupWalk,
                      PointsAt, PositionsFn, SubjectsPositions, Walk, WalkPlace, WalkPositions, marker_names,
                      still_positions, subject_walks)
from .wand import (AIM_OFFSET_MAX_RAD, GROUND_FRAME_NAMES, GROUND_FRAME_S, WAND_HEIGHT_M, WAND_M, WAND_MARKER_NAMES,
                   AimOffsets, Swing, WandPositions, WandTracking, WandWave, ground_frame_m, simulate_wand, wand_json)

__all__ = [
    # studio
    "Realism", "CameraHardware", "Studio", "Glints", "LensDeparture", "make_studio", "lens_departure_px",
    "IMAGE_WIDTH", "IMAGE_HEIGHT", "MAX_FPS", "PAN_RANGE_RAD", "TILT_RANGE_RAD", "NOMINAL_FOCAL_PX", "CEILING_M",
    "ROOM_HALF_M", "EPOCH_NS", "BACKGROUND_DN", "READ_NOISE_DN", "DEG", "PSF_SIGMA_PX", "PSF_SIGMA_RANGE_PX",
    "GAIN_DN_PER_E", "EXPOSURE_RANGE_S", "RATIONAL_RANGE", "PRISM_RANGE", "PRISM_R4", "JOINT_OFFSET_RANGE_NS",
    "JOINT_GAIN_ERROR_RANGE", "ECCENTRICITY_RANGE_RAD", "BACKLASH_RANGE_RAD", "GLINTS_RANGE", "HOT_PIXELS_RANGE",
    "HOT_PIXEL_DN", "STUCK_PIXELS_RANGE", "MAX_CAMERAS", "WALL_MOUNT_M", "stage_mounts",
    # subject
    "MARKER_NAMES", "WALK_HALF_M", "Walk", "WalkPlace", "PointsAt", "PositionsFn", "still_positions",
    "WalkPositions", "GroupWalk", "SubjectsPositions", "subject_walks", "marker_names", "MAX_SUBJECTS",
    "GROUP_RADIUS_M", "GROUP_SPIN_PERIOD_S",
    # stage
    "PanTiltAngles", "aim", "calibration_grid", "GridCommands", "SweepCommands", "CommandFn", "Servo", "run_servo",
    "encoder_readings", "backlash_play", "StageMotion", "stage_motion", "JOINT_RATE_HZ", "COMMAND_RATE_HZ",
    "JOINT_NOISE_RAD", "MOVE_SPEED", "MOVE_ACCELERATION", "SWEEP_PAN_RAD_S", "SWEEP_TILT_RAD_S",
    # frames
    "render_blobs", "ShownPoints", "NOTHING_SHOWN", "BackgroundLevel", "Reflectors", "render_frame", "visible",
    "FrameViews", "FrameRenderer", "SPURIOUS_PER_FRAME", "SURFACE_DN_AT_1M", "HALO_FRACTION", "HALO_SIGMA_PX",
    "BLUR_STEP_PX", "MAX_BLUR_SAMPLES",
    # sessions
    "SessionFiles", "Timeline", "simulate_calibration", "simulate_capture", "shifted_copy", "CAMERA_SKEW_NS",
    "BODY_MARKER_DIAMETER_M", "CONTROL_MARKER_DIAMETER_M", "IDEAL_BODY_BLOB_DIAMETER_M",
    "IDEAL_CONTROL_BLOB_DIAMETER_M", "REFLECTIVITY_RANGE",
    # wand
    "simulate_wand", "WandWave", "Swing", "AimOffsets", "WandTracking", "WandPositions", "ground_frame_m", "wand_json",
    "WAND_M", "WAND_MARKER_NAMES", "GROUND_FRAME_NAMES", "GROUND_FRAME_S", "AIM_OFFSET_MAX_RAD", "WAND_HEIGHT_M",
]
