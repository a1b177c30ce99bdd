"""CurveFlow for LeRobot: curvature-guided flow matching on SE(3)-canonical point clouds.

Importing this package registers everything the LeRobot CLIs need to find by name (the policy
config ``curveflow``, the depth-to-points processor step, the Fetch point-cloud envs and the
``kinova_gen3`` robot). Heavy dependencies (MuJoCo, rendering) are imported lazily by those modules.
"""

__version__ = "0.2.0"

# --- registrations (each line imports one module that registers with LeRobot) ---
from lerobot_curveflow import configuration_curveflow  # noqa: F401,E402  policy type 'curveflow'
from lerobot_curveflow import processor_curveflow  # noqa: F401,E402  step 'curveflow_normalizer'
from lerobot_curveflow.pointcloud import processor as _pc_processor  # noqa: F401,E402  'curveflow_depth_to_points'
from lerobot_curveflow.envs import configs as _env_configs  # noqa: F401,E402  env type 'curveflow_fetch'
from lerobot_curveflow.robots import kinova_gen3 as _kinova_gen3  # noqa: F401,E402  robot type 'kinova_gen3'
# --- end registrations ---

# Opt-in (CURVEFLOW_CACHED_DEPTH_DECODER=1): LeRobot's depth-video queries reuse open containers.
from lerobot_curveflow.data.depth_decoding import install_from_env as _install_from_env  # noqa: E402

# Opt-in (CURVEFLOW_FAST_READER=1): dataset items from memory, clouds computed once per frame.
from lerobot_curveflow.data.fast_reader import install_from_env as _install_fast_reader  # noqa: E402

_install_from_env()
_install_fast_reader()
__import__("lerobot_curveflow.data.video_backend").data.video_backend.install()  # quiet pyav fallback
