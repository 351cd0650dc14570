"""Choosing the grasp a robot executes, from GKNet's candidates (or any detector's).

Modules (none imports torch at import time, except through :mod:`gknet.pick.choose` calling the network):

* :mod:`gknet.pick.support`: the support surface, a plane fitted robustly in inverse depth;
* :mod:`gknet.pick.scoring`: the paper's bin-picking score (collision, occupancy, height) and the
  gripper model;
* :mod:`gknet.pick.pose`: pixel grasps + depth + camera -> 6-DoF grasp poses in metres
  (:func:`~gknet.pick.pose.grasp_poses`; frames as CONVENTIONS.md "3-D grasp poses");
* :mod:`gknet.pick.tracking`: the paper's grasp selection for moving objects;
* :mod:`gknet.pick.gripper`: the ``--gripper`` YAML file (PyYAML, checked key by key);
* :mod:`gknet.pick.candidates`: the ``--candidates`` JSON file;
* :mod:`gknet.pick.choose`: ``gknet pick`` as one call (:func:`~gknet.pick.choose.choose_grasp`);
* :mod:`gknet.pick.recording`: its rerun recording; :mod:`gknet.pick.scene3d`: the 3-D point cloud
  and the gripper at a pose (pick and predict recordings).
"""
