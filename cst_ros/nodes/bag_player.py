"""bag_player: the bag player node (see cst_ros.bag.player); `ros2 run cst_ros bag_player`."""
import sys

from cst_ros.bag.player import main

if __name__ == "__main__":
    sys.exit(main())
