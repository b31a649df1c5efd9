"""bag_recorder: the bag recorder node (see cst_ros.bag.recorder); `ros2 run cst_ros bag_recorder`."""
import sys

from cst_ros.bag.recorder import main

if __name__ == "__main__":
    sys.exit(main())
