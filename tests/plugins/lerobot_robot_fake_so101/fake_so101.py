import json
import time
from functools import cached_property
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot

from .config_fake_so101 import FakeSO101Config


def frame(n: int, camera: int, height: int, width: int) -> np.ndarray:
    """The image camera `camera` shows at observation `n` (1-based): uint8 [height, width, 3]."""
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([(x * 3 + 7 * n) % 256, (y * 5 + 60 * camera) % 256, (x + y + 11 * n) % 256], -1)
    return img.astype(np.uint8)


class FakeSO101(Robot):
    config_class = FakeSO101Config
    name = "fake_so101"

    def __init__(self, config: FakeSO101Config):
        super().__init__(config)
        self.config = config
        self._pos = {
            f"{m}.pos": float(v) for m, v in zip(config.motors, config.initial_positions, strict=True)
        }
        self._connected = False
        self._file = None
        self._n_obs = self._n_act = 0
        self._t0 = 0.0

    @cached_property
    def observation_features(self) -> dict[str, Any]:
        cams = dict.fromkeys(self.config.camera_names, (self.config.image_height, self.config.image_width, 3))
        return {**{f"{m}.pos": float for m in self.config.motors}, **cams}

    @cached_property
    def action_features(self) -> dict[str, type]:
        return {f"{m}.pos": float for m in self.config.motors}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        if self.config.record_path:
            self._file = open(self.config.record_path, "a", buffering=1)
        self._t0 = time.perf_counter()
        self._connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def disconnect(self) -> None:
        self._connected = False
        if self._file is not None:
            self._file.close()
            self._file = None

    def _record(self, entry: dict) -> None:
        if self._file is not None:
            self._file.write(json.dumps({**entry, "t": time.perf_counter() - self._t0}) + "\n")

    def get_observation(self) -> dict[str, Any]:
        self._n_obs += 1
        obs: dict[str, Any] = dict(self._pos)
        self._record({"obs": self._n_obs, "state": dict(self._pos)})
        for i, cam in enumerate(self.config.camera_names):
            obs[cam] = frame(self._n_obs, i, self.config.image_height, self.config.image_width)
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        unknown = set(action) - set(self.action_features)
        if unknown:
            raise ValueError(f"fake_so101: unknown action keys {sorted(unknown)}")
        sent = {k: float(v) for k, v in action.items()}
        self._pos.update(sent)
        self._n_act += 1
        self._record({"action": self._n_act, "after_obs": self._n_obs, "keys": list(action), "values": sent})
        if self.config.max_actions is not None and self._n_act >= self.config.max_actions:
            raise KeyboardInterrupt(f"fake_so101: max_actions={self.config.max_actions} reached")
        return sent
