"""difftrace: a differentiable JAX ray tracer of the 1987 brightness equation."""

from ._allocator import keep_freed_memory as keep_freed_memory
from ._cache import cache_folder as cache_folder, use_compilation_cache as use_compilation_cache
from ._effects import Effects as Effects, effects as effects
from ._examples import EXAMPLE_SCENES as EXAMPLE_SCENES, example_scene as example_scene
from ._gbuffer import GBuffer as GBuffer
from ._image import (
    ImageError as ImageError,
    check_writable as check_writable,
    read_image as read_image,
    srgb_decode as srgb_decode,
    srgb_encode as srgb_encode,
    write_image as write_image,
)
from ._mesh import Mesh as Mesh
from ._plane import Plane as Plane
from ._release import clear_caches as clear_caches
from ._render import render as render, shade as shade, shade_samples as shade_samples
from ._scene import (
    Camera as Camera,
    DirectionalLight as DirectionalLight,
    Material as Material,
    PointLight as PointLight,
    Scene as Scene,
)
from ._scene_file import (
    load_scene as load_scene,
    save_scene as save_scene,
    scene_from_dict as scene_from_dict,
    scene_to_dict as scene_to_dict,
)
from ._shading import (
    brightness as brightness,
    diffuse_light as diffuse_light,
    log_rdote as log_rdote,
    specular_light as specular_light,
)
from ._sphere import Sphere as Sphere
from ._texture import Texture as Texture
from ._tiles import MAX_SAMPLES as MAX_SAMPLES
from ._trace import trace as trace
from ._validate import SceneError as SceneError, check_scene as check_scene

__version__ = "0.1.0"
