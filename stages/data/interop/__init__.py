"""The ecosystem's dataset formats, in and out of craft's dataset file.

    robomimic       a robomimic HDF5 file -> a craft dataset (craft convert --from robomimic)
    lerobot         a craft dataset -> a LeRobotDataset v3.0 (craft export lerobot)
    lerobot_format  the v3.0 layout: paths, features, info.json
    lerobot_files   its parquet and mp4 writers
    lerobot_read    any v3.0 directory back into numpy
    lerobot_import  a LeRobot v3.0 directory -> a craft dataset (craft convert --from lerobot)
    importing       what both imports share: the settings, the demo loop, the dataset written
"""
