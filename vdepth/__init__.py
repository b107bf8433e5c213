"""vdepth: unsupervised video depth from ego-motion and disparity consensus.

The package is built in layers; a module imports only from its own layer and the ones below it
(``tests/test_layers.py`` reads every import and holds the list)::

    8  run_folder, runs, demo, demo_report,       jobs a user starts (vdepth demo | ablate | ...)
       ablate, cli
    7  inference, evaluate, predict,              using a trained model: prediction, sec. IV-B evaluation,
       stereo_reference, pose_scale, pose_eval    images and videos, the SGBM reference, the pose's ATE
    6  train, training/                           the loop (fit) and its parts: datasets, DDP, the step,
                                                  the weight average, validation, the log and progress bar
    5  config, models, checkpoint                 a run's description and its files
    4  data/, synthetic                           KITTI, snippets, augmentation, SGBM hints; the synthetic world
    3  losses                                     eq. 2, 3, 7-11
    2  warp, nets                                 eq. 7 sampling; DepthNet, PoseMaskNet
    1  atomic, errors, geometry, image,         files, the error types, eq. 1 and 4-6, resizing,
       metrics, viz                               Eigen metrics and ATE (numpy), figures
"""
__version__ = "0.1.0"
