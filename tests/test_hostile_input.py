"""Inputs a hostile or careless user can write into a job: paths outside the upload,
non-finite numbers, meshes without volume. Each is one line and exit 2, never a traceback,
and a refusal tells nothing about files outside the job's folder."""

import shutil

import pytest
import trimesh

from arxeld.errors import ArxelError
from arxeld.job import load_job

from conftest import MESHES, run_cli


@pytest.fixture
def upload(tmp_path):
    """A folder like a daemon's upload folder, with a secret file beside it."""
    folder = tmp_path / "upload"
    folder.mkdir()
    shutil.copy(MESHES / "ulna.stl", folder / "ulna.stl")
    shutil.copy(MESHES / "ulna.stl", tmp_path / "secret.stl")
    (tmp_path / "secret.yaml").write_text("name: secret\nresolution_mm: 8\nhidden_key: 1\n")
    return folder


def _refusal(upload, text):
    job = upload / "job.yaml"
    job.write_text(text)
    with pytest.raises(ArxelError) as info:
        load_job(job, confine_to=upload)
    return str(info.value)


@pytest.mark.parametrize("template, key", [
    ("mesh: {}.stl\n", "mesh"),
    ("mesh: ulna.stl\nprofile: {}.yaml\n", "profile"),
    ("mesh: ulna.stl\nregions: [{{mesh: {{path: {}.stl}}, level: 1}}]\n", "regions[0].mesh.path"),
])
@pytest.mark.parametrize("how", ["absolute", "dotdot"])
def test_confined_job_refuses_paths_outside_its_folder_alike(upload, template, key, how):
    outside = str(upload.parent) if how == "absolute" else ".."
    exists = _refusal(upload, template.format(f"{outside}/secret"))
    missing = _refusal(upload, template.format(f"{outside}/nothing-here"))
    assert f": {key}: " in exists and "(fix: " in exists and "\n" not in exists, exists
    # One answer whether or not the outside file exists, and nothing read from it.
    assert exists.replace("secret", "X") == missing.replace("nothing-here", "X")
    assert "not found" not in exists and "hidden_key" not in exists


def test_confined_job_refuses_a_symlink_pointing_out(upload):
    (upload / "link.stl").symlink_to(upload.parent / "secret.stl")
    assert "mesh: 'link.stl' is not a file of this job's upload" in _refusal(upload, "mesh: link.stl\n")


def test_confined_job_inside_its_folder_loads(upload):
    (upload / "job.yaml").write_text("mesh: ulna.stl\nunits: m\nprofile: anycubic-kossel\n")
    assert load_job(upload / "job.yaml", confine_to=upload).job.mesh == "ulna.stl"


@pytest.mark.parametrize("text, key", [
    ("mesh: ulna.stl\nscale: .inf\n", "scale"),
    ("mesh: ulna.stl\nresolution: .nan\n", "resolution"),
    ("mesh: ulna.stl\nregions: [{sphere: {center: [.nan, 0, 0], radius: 1}, level: 1}]\n", "regions[0].sphere.center[0]"),
    ("mesh: ulna.stl\nregions: [{sphere: {center: [0, 0, 0], radius: .inf}, level: 1}]\n", "regions[0].sphere.radius"),
    ("mesh: ulna.stl\nregions: [{spline: {points: [[0, 0, 0], [1, -.inf, 0]], radius: 1}, level: 1}]\n",
     "regions[0].spline.points[1][1]"),
])
def test_non_finite_numbers_are_one_line_exit_2(write_job, text, key):
    result = run_cli("plan", write_job(text))
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert f": {key}: " in result.stderr and "finite number" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_non_finite_profile_value_is_refused(tmp_path):
    profile = tmp_path / "p.yaml"
    profile.write_text("name: p\nresolution_mm: .inf\nmachine: {build_radius_mm: 90, build_height_mm: 300}\n"
                       "temperatures: {hotend_c: 200}\n")
    result = run_cli("profiles", "validate", profile)
    assert result.returncode == 2 and "resolution_mm: " in result.stderr and "finite" in result.stderr


@pytest.mark.parametrize("section, key", [("nozzle", "joint_radius_mm"), ("nozzle", "cone_length_mm"),
                                          ("wire", "knot_mm"), ("wire", "line_width_mm")])
def test_a_hot_end_size_past_a_metre_is_one_line_exit_2(write_job, tmp_path, section, key):
    """1e308 is finite, but the planner's geometry overflows on it (a traceback before this
    bound): every size of the hot end and the strand's motion is held within 1000 mm."""
    profile = tmp_path / "huge.yaml"
    profile.write_text(f"name: huge\nresolution_mm: 8\nmachine: {{build_radius_mm: 90, build_height_mm: 300}}\n"
                       f"temperatures: {{hotend_c: 200}}\n{section}: {{{key}: 1e308}}\n")
    result = run_cli("plan", write_job(f"mesh: ulna.stl\nunits: m\nscale: 0.6667\nprofile: {profile}\n"))
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert f"{section}.{key}: " in result.stderr and "at most 1000" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_mesh_without_volume_is_refused(tmp_path):
    trimesh.Trimesh(vertices=[[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], faces=[[0, 1, 2], [1, 3, 2]]) \
        .export(tmp_path / "flat.stl")
    (tmp_path / "job.yaml").write_text("mesh: flat.stl\n")
    result = run_cli("plan", tmp_path / "job.yaml", "--out", tmp_path / "out")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "mesh: " in result.stderr and "encloses no volume" in result.stderr


@pytest.mark.parametrize("url", ["http://[::1", "http://h:99999", "http://h:abc", "ftp://x", "http://"])
@pytest.mark.parametrize("where", ["global", "command", "environment"])
def test_a_malformed_daemon_url_is_one_line_exit_2(url, where):
    args, env = {"global": (["--url", url, "jobs"], {}), "command": (["jobs", "--url", url], {}),
                 "environment": (["jobs"], {"ARXELD_URL": url})}[where]
    result = run_cli(*args, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and "--url" in result.stderr and "http://HOST:PORT" in result.stderr
