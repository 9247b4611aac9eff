"""The launch file and the RViz view: the launch builds where launch_ros is installed, else its
arguments and the escalation past the node's shutdown are checked in its source; the RViz file is
valid YAML that shows the node's real topics in its frame."""
import ast
import importlib.util
from pathlib import Path

import pytest
import yaml

from hessianforge_ros.config import NodeConfig
from hessianforge_ros.tools.mapper import NODE_NAME

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "launch" / "mapper.launch.py"
RVIZ = ROOT / "rviz" / "mapper.rviz"
ARGUMENTS = {"points", "params_file", "base_frame", "use_sim_time", "shutdown_timeout", "rviz"}


def _declared(tree: ast.AST) -> set[str]:
    return {node.args[0].value for node in ast.walk(tree)
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "DeclareLaunchArgument"}


def test_launch_file_declares_its_arguments_and_outlasts_the_node_shutdown():
    tree = ast.parse(LAUNCH.read_text())
    assert _declared(tree) == ARGUMENTS
    defaults = {node.args[0].value: kw.value.value for node in ast.walk(tree)
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "DeclareLaunchArgument"
                for kw in node.keywords if kw.arg == "default_value" and isinstance(kw.value, ast.Constant)}
    assert float(defaults["shutdown_timeout"]) == NodeConfig().shutdown_timeout
    assert defaults["points"] == NodeConfig().input_topic
    margin = next(node.value.value for node in ast.walk(tree) if isinstance(node, ast.Assign)
                  and getattr(node.targets[0], "id", None) == "SAVE_MARGIN_S")
    assert margin > 0  # SIGTERM comes this long after the node's own bound on its shutdown


def test_launch_file_builds_its_description_where_launch_ros_is_installed():
    if importlib.util.find_spec("launch_ros") is None or importlib.util.find_spec("launch") is None:
        pytest.skip("launch_ros is not installed here (not on PyPI)")
    spec = importlib.util.spec_from_file_location("mapper_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    assert {a.name for a in description.get_launch_arguments()} == ARGUMENTS


def test_rviz_view_shows_the_node_topics_in_the_map_frame():
    view = yaml.safe_load(RVIZ.read_text())
    manager = view["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == NodeConfig().map_frame
    topics = {d["Class"].split("/")[-1]: d["Topic"]["Value"] for d in manager["Displays"] if "Topic" in d}
    assert topics == {"MarkerArray": f"/{NODE_NAME}/mesh", "Path": f"/{NODE_NAME}/path",
                      "Odometry": f"/{NODE_NAME}/odometry", "PointCloud2": f"/{NodeConfig().input_topic}"}
    durability = {d["Topic"]["Value"]: d["Topic"]["Durability Policy"] for d in manager["Displays"] if "Topic" in d}
    assert durability[f"/{NODE_NAME}/mesh"] == durability[f"/{NODE_NAME}/path"] == "Transient Local"
