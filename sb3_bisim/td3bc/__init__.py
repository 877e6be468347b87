from sb3_bisim.td3bc.online import continue_online, seed_replay_buffer
from sb3_bisim.td3bc.stacked import StackedTD3BC, train_seeds
from sb3_bisim.td3bc.td3bc import TD3BC

__all__ = ["TD3BC", "StackedTD3BC", "continue_online", "seed_replay_buffer", "train_seeds"]
