"""Defaults and choices that the command line shows, in a module that imports nothing heavy (no Newton, Warp or
torch), so that ``mgwarp VERB --help`` answers at once; the library modules take them from here."""

#: MP spacing of a sampled skin [m]; about 1,000 MPs on the shipped dual-arm robot.
DEFAULT_SPACING = 0.025
#: The skin regions whose outermost MPs the data traversals track (the shipped robot's hands and forearms).
DEFAULT_TRACKED_REGIONS = ("left_hand", "right_hand", "left_forearm", "right_forearm")
#: The paper's pushing tasks (``mgwarp.control.tasks``; the defaults of every verb that runs tasks), every task (with
#: the single-arm ``push``) and the controllers (``mgwarp.control.controllers``).
TASKS = ("sequential", "simultaneous")
TASK_CHOICES = (*TASKS, "push")
CONTROLLERS = ("learned", "dls", "hybrid")
#: What the MP colours of an exported USD stage show.
COLOR_BY = ("region", "link")
