"""Closed loop in simulation: a stored classifier as the knot FSM's sensor (paper §5.4 limitation 5,
§5.5's first future direction; notebook 11).

The simulated SO-101 (:mod:`rugbot.sim`) ties a run of knots, one commanded primitive instance at a
time. A *supervisor* watches the recorded frames (20 fps) and, after each instance, decides whether
the next may start or the instance must be redone. Faults are injected by seeded, named options,
and ground truth says, from the knot's tolerances (:mod:`rugbot.knot`), whether each knot was tied.

**Episodes.** Episode ``i`` plans as the simulator's episodes do (:func:`rugbot.sim.episode.plan`),
from its own random stream (index ``EPISODE_BASE + i``, apart from the training episodes), with
``closed_loop.joint_noise_rad`` as the arm's placement error. Each instance is rolled out under
physics from the state the previous one left (``mujoco.rollout``, state carried over), so an
episode whose supervisor never intervenes is, frame for frame, the scripted episode.

**Faults** (``closed_loop.fault_rates``; drawn per instance and attempt, the same for every
supervisor, so all are compared on the same faults):

* ``loop_miss`` (LOOP_R, LOOP_L): the whole loop is placed ``loop_miss_m`` outside its thread --
  the hook misjudges where the thread is (a thread pushed aside by the last knot); the wrap goes
  round nothing;
* ``yarn_drop`` (PULL): the gripper opens as PULL starts -- a release sent early -- so the tails
  are not drawn and the yarn is lost: the knot must be tied again from GRASP;
* ``stall`` (GRASP .. BEAT): the set-points freeze at a phase in ``stall_phase`` for the rest of
  the instance -- the servo's overload cut-out, e.g. the yarn snagging -- so its later points are
  never reached.

**Ground truth** (:func:`instance_verdict`, :class:`KnotLedger`). An instance is done right when
the hook tip passes within each of its points' tolerances (``Via.tol_m``) and the gripper holds
the yarn from GRASP through PULL. A knot is tied when a held yarn was wrapped round both threads,
drawn tight by PULL and beaten; a drop loses the yarn and its wraps.

**The classifier supervisor's policy.** The sensor is the robot's (all 13 features) or an
observer's (x, y, vx, vy, engaged: what an overhead camera gives); the model must have been
trained on exactly those features. The model's window is centred, so frame u's class is known at
frame u + k (k = half the window): each decision at frame t reads frames <= t only. Per frame the
class is the raw argmax, or the causal FSM filter's (:meth:`rugbot.decoding.FsmDecoder.forward`,
restarted at every redo, since a redo is a transition the knot's FSM does not have). Only the
knot's own sub-actions (GRASP .. BEAT) are judged; ADVANCE and RESET go on when their motion ends.
When an instance's motion ends the arm holds still, and at every frame the supervisor computes the
share of the instance's frames recognised as the commanded sub-action; when it reaches the
threshold the next instance starts; when it has not after ``k + wait_frames`` frames, the instance
is redone -- a PULL from GRASP (a PULL not recognised may have lost its yarn), anything else by
itself -- up to ``max_attempts`` attempts. The threshold is chosen per supervisor on the
validation episodes (:func:`choose_thresholds`: best Youden J, fail-detection against the ground
truth; the scored episodes are others).

**Modules.** :mod:`.robot` (the arm one instance at a time, faults, ground truth), :mod:`.supervisors`
(open loop, oracle, classifier), :mod:`.experiment` (episodes, the comparison, its tables) and
:mod:`.show` (the timeline, the video, the closing paragraph).

**The reference supervisors.** *Open loop*: the script, every fault unnoticed. *Oracle*: the
ground truth at the end of each instance's motion; it redoes a failed instance at once, from
GRASP when the yarn was lost.
"""
from rugbot.closed_loop.experiment import (NO_FAULT, Config, EpisodeResult, Outcome, by_fault, choose_thresholds,
                                           closed_loop_params, configs, context, knot_of_slot, placement, run,
                                           run_episode, summary, supervisor_of)
from rugbot.closed_loop.robot import (DROP_OPEN_PHASE, EPISODE_BASE, FAULT_KINDS, JUDGED, SENSORS, VAL_BASE, Cell,
                                      ClosedLoopError, Fault, Instance, KnotLedger, SensorError, draw_fault,
                                      instance_verdict)
from rugbot.closed_loop.show import Example, commanded, describe, example, plot_timeline, write_video
from rugbot.closed_loop.supervisors import (Classifier, OpenLoop, Oracle, Supervisor, classifier, from_run,
                                            stored_run)

__all__ = ["Cell", "Classifier", "ClosedLoopError", "Config", "DROP_OPEN_PHASE", "EPISODE_BASE",
           "EpisodeResult", "Example", "FAULT_KINDS", "Fault", "Instance", "JUDGED", "KnotLedger", "NO_FAULT",
           "OpenLoop", "Oracle", "Outcome", "SENSORS", "SensorError", "Supervisor", "VAL_BASE", "by_fault",
           "choose_thresholds", "classifier", "closed_loop_params", "commanded", "configs", "context",
           "describe", "draw_fault", "example", "from_run", "instance_verdict", "knot_of_slot", "placement",
           "plot_timeline", "run", "run_episode", "stored_run", "summary", "supervisor_of", "write_video"]
