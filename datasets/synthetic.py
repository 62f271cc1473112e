"""The synthetic scene generator lives in the package: :mod:`sadnet_sfm.scenes.synthetic`
(re-exported here; ``python -m datasets.synthetic`` still runs it from the repository)."""

from sadnet_sfm.scenes.synthetic import (  # noqa: F401
    SceneConfig,
    SyntheticScene,
    intrinsics,
    look_at,
    main,
    make_cameras,
    make_object_mesh,
    make_room_mesh,
    render_scene,
    roll_about_optical_axis,
    scene_config,
    write_scene,
)

if __name__ == "__main__":
    main()
