"""Choosing the grasp a robot executes, from GKNet's candidates (or any detector's).

Modules (none imports torch at import time, except through :mod:`gknet.pick.choose` calling the network):

* :mod:`gknet.pick.scoring`: the paper's bin-picking score (collision, occupancy, height), the
  gripper model, the support plane fitted in inverse depth;
* :mod:`gknet.pick.tracking`: the paper's grasp selection for moving objects;
* :mod:`gknet.pick.gripper`: the ``--gripper`` YAML file (PyYAML, checked key by key);
* :mod:`gknet.pick.candidates`: the ``--candidates`` JSON file;
* :mod:`gknet.pick.choose`: ``gknet pick`` as one call (:func:`~gknet.pick.choose.choose_grasp`);
* :mod:`gknet.pick.recording`: its rerun recording.
"""
