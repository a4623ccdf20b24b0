"""rodyn_ros: an ament_python package (builds with colcon) that also installs with pip into a venv.

Every third-party dependency is pinned here and only here; the Makefile installs from this file.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'rodyn_ros'

# The ML core (model, data, training, eval) and the bag converter: no rclpy needed.
CORE = [
    'numpy==2.4.6',
    'pyyaml==6.0.4',
    'tqdm==4.70.1',
    'opencv-python-headless==5.1.0.95',  # image resize and jpeg/png decode; headless: no libGL
    'zarr==2.18.7',      # zarr v2 API + format: what Diffusion Policy's ReplayBuffer reads
    'numcodecs==0.15.2',
    'rosbags==0.11.9',   # rosbag2 (mcap + sqlite3) reading/writing without a ROS install
    'mcap==1.6.0',       # streaming reader to salvage truncated / corrupt mcap files
    'torch==2.13.0',     # CPU build on local disk; see docs/install.md for GPU machines
    'safetensors==0.8.0',
    'pillow==13.0.0',    # GIFs of imagined rollouts
]
# ROS 2 Jazzy from PyPI wheels for a plain venv; in a full ROS install these come from the distro.
ROS = [
    'ros-jazzy-rclpy[fastrtps]==7.1.6',
    'ros-jazzy-common-interfaces==5.3.6',
]
# Meta-World demonstrations (`rodyn sim`); rendering also needs an offscreen GL (see Makefile: system-deps).
SIM = ['metaworld==3.1.1', 'mujoco==3.3.0', 'packaging==26.4']
# The kinematic robot mask (mask_source: kinematic) needs MuJoCo only; its pin is SIM's.
KINEMATIC = [r for r in SIM if r.startswith('mujoco==')]
# Gymnasium environments over the world model (rodyn_ros.envs).
GYM = ['gymnasium==1.4.0']
TEST = ['pytest==9.2.0', 'pytest-timeout==2.4.0', 'ruff==0.17.7', 'scipy==1.17.1',
        'scikit-image==0.26.0']  # the reference SSIM the tests compare against

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=[PACKAGE, f'{PACKAGE}.*', 'msg_adapters', 'msg_adapters.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml')),
        (f'share/{PACKAGE}/models/default', glob('models/default/*.json') + glob('models/default/*.safetensors')),
        (f'share/{PACKAGE}/launch', glob('launch/*.launch.py')),
        # the player's default source (`ros2 run rodyn_ros player` with no argument)
        (f'share/{PACKAGE}/samples/metaworld_push_bag', glob('samples/metaworld_push_bag/*')),
    ],
    python_requires='>=3.10',
    install_requires=CORE,
    extras_require={'ros': ROS, 'sim': SIM, 'kinematic': KINEMATIC, 'test': TEST, 'gym': GYM},
    zip_safe=True,
    maintainer='rodyn_ros maintainers',
    maintainer_email='maintainers@rodyn-ros.dev',
    description='RoDyn robot-dynamic 2.5D world model for ROS 2',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'rodyn = rodyn_ros.cli:main',
            'bag2dataset = rodyn_ros.data.bag2dataset:main',
            'predictor = rodyn_ros.nodes.launch_predictor:main',
            'player = rodyn_ros.nodes.player:main',
        ],
    },
)
