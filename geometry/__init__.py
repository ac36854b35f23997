"""The camera-geometry core: cameras, conventions, rays, sampling, compositing, encoding, paths, poses.

Imports nothing from ``models`` or ``pipeline``. One convention throughout: OpenCV axes, ``c2w``
camera-to-world, rays through pixel centres (see docs/CONVENTIONS.md).
"""

from geometry.boxes import enclosing_cube, normalize_to_box, ray_box_interval
from geometry.cameras import Cameras, check_rigid
from geometry.compositing import (
    LAST_DELTA,
    accumulate,
    alpha_from_density,
    composite_depth,
    composite_rgb,
    deltas_from_t,
    packed_accumulate,
    packed_before,
    packed_distortion,
    packed_from,
    packed_median_depth,
    packed_transmittance,
    packed_weights,
    segment_starts,
    transmittance_from_density,
    weights_from_density,
)
from geometry.conventions import (
    c2w_to_colmap,
    c2w_to_rigid3d,
    c2w_to_viser,
    colmap_to_c2w,
    make_transform,
    opencv_to_opengl_c2w,
    opengl_to_opencv_c2w,
    pinhole_from_fov,
    rigid3d_to_c2w,
    rigid_inverse,
    vertical_fov,
    viser_to_c2w,
)
from geometry.encoding import encoded_size, positional_encoding
from geometry.errors import InputError, RunError
from geometry.paths import (
    OrbitSpec,
    angular_steps_deg,
    arc,
    captured_arc_deg,
    look_at,
    orbit,
    orbit_from_cameras,
    orbit_through,
    spiral,
)
from geometry.poses import (
    Sim3,
    TrajectoryComparison,
    absolute_trajectory_error,
    compare_trajectories,
    rotation_error_deg,
    umeyama,
)
from geometry.rays import RayBundle, image_rays, pixel_grid, rays_from_pixels, sample_patches, sample_pixels
from geometry.sampling import merge_samples, midpoints_to_bins, sample_pdf, stratified_t
from geometry.triangulation import hat_weights, triangulate_path
