-- wrk script for bench/bench_server.py --wrk: POST /api/similar {"id": N, "k": 10, "method": M}
-- for random ids N among 1..MAX_ID.  Arguments (after --): MAX_ID METHOD.
local max_id, method = 1, "word"

function setup(thread)
  -- each thread its own random sequence
  thread:set("seed", math.random(1, 2 ^ 30))
end

function init(args)
  max_id = tonumber(args[1]) or 1
  method = args[2] or "word"
  math.randomseed(seed or 1)
end

function request()
  local body = string.format('{"id": %d, "k": 10, "method": "%s"}',
                             math.random(1, max_id), method)
  return wrk.format("POST", "/api/similar", {["Content-Type"] = "application/json"}, body)
end
